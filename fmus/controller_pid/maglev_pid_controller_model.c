/* The PID levitation controller: the C twin of fmus/controller_pid/maglev_pid_controller_model.py.
 *
 * Also this binary's ChannelModel (channel_model()): what the Python wrapper
 * fmus/controller_pid/maglev_pid_controller_fmu.py gives ChannelController (PARAMS, N_STATES,
 * matrices).
 */
#include "maglev_pid_controller_model.h"

#include <string.h>

const char *const PID_PARAM_NAMES[N_PID_PARAMS] = {"kp", "kd", "ka", "ki", "Tf"};

PidParams pid_params(const double *v)
{
    PidParams p;
    p.kp = v[0], p.kd = v[1], p.ka = v[2], p.ki = v[3], p.Tf = v[4];
    return p;
}

int check_params(const PidParams *p, ProblemSink sink, void *ctx)
{
    static const char *const time_constants[] = {"Tf", NULL};
    const double values[N_PID_PARAMS] = {p->kp, p->kd, p->ka, p->ki, p->Tf};
    return channel_parameter_problems(PID_PARAM_NAMES, values, N_PID_PARAMS, time_constants,
                                      "every term must push towards the nominal gap", sink, ctx);
}

void pid_matrices(const PidParams *p, StateSpace *ss)
{
    memset(ss, 0, sizeof *ss);
    ss->n = N_STATES;
    ss->A[0][0] = -1.0 / p->Tf, ss->A[0][1] = 0.0;
    ss->A[1][0] = 0.0, ss->A[1][1] = 0.0;
    ss->B[0][0] = 0.0, ss->B[0][1] = 1.0 / p->Tf;
    ss->B[1][0] = 0.0, ss->B[1][1] = 1.0;
    ss->C[0] = -p->kd / p->Tf, ss->C[1] = p->ki;
    ss->D[0] = p->ka, ss->D[1] = p->kp + p->kd / p->Tf;
}

/* --- this binary's ChannelModel (maglev_pid_controller_fmu.py: MaglevPidController) --------- */
static int channel_check_params(const double *values, ProblemSink sink, void *ctx)
{
    PidParams p = pid_params(values);
    return check_params(&p, sink, ctx);
}

static void channel_matrices(const double *values, StateSpace *ss)
{
    PidParams p = pid_params(values);
    pid_matrices(&p, ss);
}

const ChannelModel *channel_model(void)
{
    static const ChannelModel model = {
        "PID levitation controller", N_STATES, N_PID_PARAMS, PID_PARAM_NAMES, channel_check_params, channel_matrices,
    };
    return &model;
}
