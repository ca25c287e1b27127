/* The UTM-01 levitation controller: the C twin of fmus/controller/maglev_controller_model.py.
 *
 * Also this binary's ChannelModel (channel_model()): what the Python wrapper
 * fmus/controller/maglev_controller_fmu.py gives ChannelController (PARAMS, N_STATES, matrices).
 */
#include "maglev_controller_model.h"

#include <string.h>

const char *const CONTROLLER_PARAM_NAMES[N_CONTROLLER_PARAMS] = {"k1", "k2", "k3", "k4", "k5", "T1", "T2",
                                                                 "T3", "T4", "T5", "V1", "V2", "V3"};

ControllerParams controller_params(const double *v)
{
    ControllerParams p;
    p.k1 = v[0], p.k2 = v[1], p.k3 = v[2], p.k4 = v[3], p.k5 = v[4];
    p.T1 = v[5], p.T2 = v[6], p.T3 = v[7], p.T4 = v[8], p.T5 = v[9];
    p.V1 = v[10], p.V2 = v[11], p.V3 = v[12];
    return p;
}

int check_params(const ControllerParams *p, ProblemSink sink, void *ctx)
{
    static const char *const time_constants[] = {"T1", "T2", "T3", "T4", "T5", NULL};
    const double values[N_CONTROLLER_PARAMS] = {p->k1, p->k2, p->k3, p->k4, p->k5, p->T1, p->T2,
                                                p->T3, p->T4, p->T5, p->V1, p->V2, p->V3};
    return channel_parameter_problems(CONTROLLER_PARAM_NAMES, values, N_CONTROLLER_PARAMS, time_constants, "", sink,
                                      ctx);
}

void utm01_matrices(const ControllerParams *p, StateSpace *ss)
{
    memset(ss, 0, sizeof *ss);
    ss->n = N_ESTIMATOR;
    /* x1' = (V2 (x2 - x1) + x3) / T2 */
    ss->A[0][0] = -p->V2 / p->T2, ss->A[0][1] = p->V2 / p->T2, ss->A[0][2] = 1.0 / p->T2;
    /* x2' = (a - x1 + V1 x4) / T1 */
    ss->A[1][0] = -1.0 / p->T1, ss->A[1][3] = p->V1 / p->T1, ss->B[1][0] = 1.0 / p->T1;
    /* x3' = (x2 - x1 - V1 x3) / T3 */
    ss->A[2][0] = -1.0 / p->T3, ss->A[2][1] = 1.0 / p->T3, ss->A[2][2] = -p->V1 / p->T3;
    /* x4' = (g - x5 - V3 x4) / T4 */
    ss->A[3][3] = -p->V3 / p->T4, ss->A[3][4] = -1.0 / p->T4, ss->B[3][1] = 1.0 / p->T4;
    /* x5' = x4 / T5 */
    ss->A[4][3] = 1.0 / p->T5;
    /* dv = k1 a - k1 x1 + (k2 - k1 V1) x2 + k3 x3 + (k1 V1 + k4) x4 + k5 x5 */
    ss->C[0] = -p->k1, ss->C[1] = p->k2 - p->k1 * p->V1, ss->C[2] = p->k3, ss->C[3] = p->k1 * p->V1 + p->k4,
    ss->C[4] = p->k5;
    ss->D[0] = p->k1, ss->D[1] = 0.0;
}

/* --- this binary's ChannelModel (maglev_controller_fmu.py: MaglevController) ---------------- */
static int channel_check_params(const double *values, ProblemSink sink, void *ctx)
{
    ControllerParams p = controller_params(values);
    return check_params(&p, sink, ctx);
}

static void channel_matrices(const double *values, StateSpace *ss)
{
    ControllerParams p = controller_params(values);
    utm01_matrices(&p, ss);
}

const ChannelModel *channel_model(void)
{
    static const ChannelModel model = {
        "UTM-01 levitation controller", N_ESTIMATOR,          N_CONTROLLER_PARAMS, CONTROLLER_PARAM_NAMES,
        channel_check_params,           channel_matrices,
    };
    return &model;
}
