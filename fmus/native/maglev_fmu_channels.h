/* The controller FMUs' eight linear channels: their algebra and the ChannelController FMU logic.
 *
 * The C twin of fmus/maglev_fmu_channels.py. Each channel is x' = A x + B y, dv = C x + D y with
 * y = (acc, gap) (a StateSpace); the UTM-01 and PID model files (fmus/controller/
 * maglev_controller_model.c, fmus/controller_pid/maglev_pid_controller_model.c) build their
 * matrices and check their parameters with the algebra declared here, and each provides the
 * ChannelModel of its binary (channel_model()), as each Python wrapper subclasses
 * ChannelController with its PARAMS, N_STATES and matrices(). maglev_fmu_channels.c defines
 * the layer's model_* functions (fmus/native/maglev_fmu_support.h) for every such binary.
 *
 * Arrays are row-major: a matrix M[i][j] of a StateSpace, the states x[c][i] of channel c. The
 * (channels, n) arrays are taken without const (a pointer to an array of const is another type in
 * C99): the functions write only their last argument.
 */
#ifndef MAGLEV_FMU_CHANNELS_H
#define MAGLEV_FMU_CHANNELS_H

#define N_CHANNELS 8
#define CHANNEL_MAX_STATES 5 /* UTM-01's estimator; the PID has 2 */
#define N_MEASUREMENTS 2     /* y = (acc, gap) */
#define CHANNEL_MAX_PARAMS 16
#define CACHE_SIZE 8 /* step sizes whose exact step matrices are kept (a master rarely uses more) */
/* the augmented system of discretise(): (x, y, ydot) */
#define EXPM_MAX_N (CHANNEL_MAX_STATES + 2 * N_MEASUREMENTS)

/* One controller channel: x' = A x + B y, dv = C x + D y, y = (a, g); n states (<= CHANNEL_MAX_STATES). */
typedef struct {
    int n;
    double A[CHANNEL_MAX_STATES][CHANNEL_MAX_STATES];
    double B[CHANNEL_MAX_STATES][N_MEASUREMENTS];
    double C[CHANNEL_MAX_STATES];
    double D[N_MEASUREMENTS];
} StateSpace;

/* Exact discretisation over a step h with inputs linear in time (first-order hold):
 * x(h) = Phi x(0) + Gamma0 y(0) + Gamma1 ydot, exact for y(t) = y(0) + ydot t. */
typedef struct {
    double Phi[CHANNEL_MAX_STATES][CHANNEL_MAX_STATES];
    double Gamma0[CHANNEL_MAX_STATES][N_MEASUREMENTS];
    double Gamma1[CHANNEL_MAX_STATES][N_MEASUREMENTS];
} Discretised;

/* (M, D, CB) of voltage_and_derivative(): M = [C, A^T C] (n, 2), CB = B^T C. */
typedef struct {
    double M[CHANNEL_MAX_STATES][2];
    double D[N_MEASUREMENTS];
    double CB[N_MEASUREMENTS];
} Fused;

typedef double ChannelStates[N_CHANNELS][CHANNEL_MAX_STATES]; /* x of every channel */
typedef double Measurements[N_CHANNELS][N_MEASUREMENTS];      /* y (or ydot) of every channel */

/* Receives one readable problem text (of channel_parameter_problems and a model's check_params). */
typedef void (*ProblemSink)(void *ctx, const char *text);

/* --- the algebra (maglev_fmu_channels.py, module level) ---------------------------------- */
/* One message for every impossible controller parameter, to sink; returns how many. Every value
 * must be finite, the time_constants (names, NULL-terminated) > 0 s, and, if gains_reason is
 * given (not NULL nor ""), every other value >= 0 (the message gives that reason). */
int channel_parameter_problems(const char *const *names, const double *values, int n_values,
                               const char *const *time_constants, const char *gains_reason, ProblemSink sink,
                               void *ctx);

void measurements(const double *acc, const double *gap, Measurements y);
void voltage(ChannelStates x, Measurements y, const StateSpace *ss, double *v);
void derivatives(ChannelStates x, Measurements y, const StateSpace *ss, ChannelStates xdot);
void fuse_channel(const StateSpace *ss, Fused *fused);
void voltage_and_derivative(ChannelStates x, const double *acc, const double *gap, const double *acc_rate,
                            const double *gap_rate, const Fused *fused, int n, double *v, double *vdot);
/* exp(a) of the n x n row-major a (n <= EXPM_MAX_N) into e: scipy.linalg.expm's algorithm
 * (Al-Mohy and Higham 2009: Pade degree and scaling from exact 1-norms of powers, the
 * triangular squaring of Higham's Code Fragment 2.1). */
void expm(const double *a, int n, double *e);
void discretise(const StateSpace *ss, double h, Discretised *disc);
void advance(ChannelStates x, Measurements y, Measurements ydot, const Discretised *disc, int n,
             ChannelStates x_new);

/* --- what a controller model file provides (the Python wrapper's PARAMS, N_STATES, matrices) --- */
typedef struct {
    const char *description;
    int n_states;                    /* states per channel */
    int n_params;                    /* Real FMI parameters, found by name */
    const char *const *param_names;  /* in the order of the Python parameter dataclass */
    /* check_params: sink every problem of the parameter values (in param_names' order); how many */
    int (*check_params)(const double *values, ProblemSink sink, void *ctx);
    /* matrices: the channel's matrices for valid parameter values */
    void (*matrices)(const double *values, StateSpace *ss);
} ChannelModel;

/* Defined by the controller model file linked into the binary (one per binary). */
const ChannelModel *channel_model(void);

#endif
