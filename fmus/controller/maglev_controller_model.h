/* The UTM-01 levitation controller: 8 independent channels, one per circuit.
 *
 * The C twin of fmus/controller/maglev_controller_model.py (and of the PARAMS / N_STATES /
 * matrices of its FMU wrapper, maglev_controller_fmu.py, through channel_model()). Each channel
 * is the linear state-space system (docs/equations.md, Table 1 of the paper)
 *
 *     x' = As x + Ls y,     dv = Cs x + Ds y,     y = (a, g)
 *
 * with a the absolute sensor acceleration [m/s^2, down +], g the sensor gap deviation [m] and
 * dv the voltage deviation [V]. The channel algebra is fmus/native/maglev_fmu_channels.h.
 */
#ifndef MAGLEV_CONTROLLER_MODEL_H
#define MAGLEV_CONTROLLER_MODEL_H

#include "maglev_fmu_channels.h"

#define N_ESTIMATOR 5
#define STATE_SIZE (N_CHANNELS * N_ESTIMATOR) /* 40 */
#define N_CONTROLLER_PARAMS 13

/* UTM-01 gains and time constants (Table 1 of the paper); the defaults are the FMU's start values. */
typedef struct {
    double k1, k2, k3, k4, k5; /* gains of Eq. 26 [-] */
    double T1, T2, T3, T4, T5; /* estimator time constants [s] */
    double V1, V2, V3;         /* estimator coefficients [-] */
} ControllerParams;

/* the field names, in the order of ControllerParams (the FMI parameters) */
extern const char *const CONTROLLER_PARAM_NAMES[N_CONTROLLER_PARAMS];

/* ControllerParams from values in the order of CONTROLLER_PARAM_NAMES */
ControllerParams controller_params(const double *values);
/* A readable message for every impossible value (to sink): all finite, the time constants T > 0. */
int check_params(const ControllerParams *p, ProblemSink sink, void *ctx);
/* As, Ls and the voltage law of Eq. 26, with the reconstruction of Eq. 22a in docs/equations.md. */
void utm01_matrices(const ControllerParams *p, StateSpace *ss);

#endif
