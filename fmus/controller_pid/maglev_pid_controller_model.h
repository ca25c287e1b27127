/* A classic EMS levitation controller: feedback on gap, gap rate, acceleration and the gap's integral.
 *
 * The C twin of fmus/controller_pid/maglev_pid_controller_model.py (and of the PARAMS /
 * N_STATES / matrices of its FMU wrapper, maglev_pid_controller_fmu.py, through
 * channel_model()). One channel per magnet circuit (8 in all):
 *
 *     dv = kp g + kd gdot_f + ka a + ki integral(g) dt
 *
 * with g the sensor gap deviation [m, + = larger gap], a the absolute sensor acceleration
 * [m/s^2, down +] and gdot_f = (g - x_f) / Tf, x_f' = (g - x_f) / Tf, a first-order filtered
 * differentiator. As a state-space system per channel, y = (a, g): x = (x_f, x_i),
 * x' = A x + B y, dv = C x + D y, D = [ka, kp + kd / Tf].
 */
#ifndef MAGLEV_PID_CONTROLLER_MODEL_H
#define MAGLEV_PID_CONTROLLER_MODEL_H

#include "maglev_fmu_channels.h"

#define N_STATES 2 /* filtered gap x_f [m], gap integral x_i [m.s] */
#define N_PID_PARAMS 5

/* Gains of one channel (SI: volts per unit of the signal) and the filter time constant; the
 * defaults are the FMU's start values. */
typedef struct {
    double kp; /* V/m on the gap deviation */
    double kd; /* V.s/m on the filtered gap rate */
    double ka; /* V.s2/m on the sensor acceleration */
    double ki; /* V/(m.s) on the gap's integral */
    double Tf; /* s, time constant of the differentiator's filter */
} PidParams;

/* the field names, in the order of PidParams (the FMI parameters) */
extern const char *const PID_PARAM_NAMES[N_PID_PARAMS];

/* PidParams from values in the order of PID_PARAM_NAMES */
PidParams pid_params(const double *values);
/* A readable message for every impossible value (to sink): all finite, Tf > 0, the gains >= 0. */
int check_params(const PidParams *p, ProblemSink sink, void *ctx);
/* The channel's matrices for gains p. */
void pid_matrices(const PidParams *p, StateSpace *ss);

#endif
