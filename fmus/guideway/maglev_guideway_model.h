/* Equations of the guideway: a line of simply supported spans and its surface irregularity
 * (C99, libc and libm only).
 *
 * The C twin of fmus/guideway/maglev_guideway_model.py: the same functions under the same names
 * (check_params, window_width, window_start, active_spans, step_geometry, point_geometry,
 * modal_force, modal_rates, advance, active_surface, midspan_values, read_profile_csv,
 * Irregularity), the same conventions, the same operations in the same order where the Python
 * spells them out. Nothing here knows about FMI (the messages only borrow the layer's
 * fmu_repr_float and fmu_repr_str); fmus/guideway/maglev_guideway_fmu.c is the FMU around it.
 *
 * Conventions (docs/equations.md): track coordinate x [m], the first span starts at x = 0, a rigid
 * approach before it and rigid ground after the last span; deflections positive downward. Each
 * span has n_modes mass-normalised modes phi_n(x) = sqrt(2/(m L)) sin(n pi x_local / L) and the
 * modal equations qdd + 2 xi omega qd + omega^2 q = sum_k phi_n(x_k) F_k (F_k down on the rail).
 * Modal coordinates are arrays of n_spans x modes_active doubles, span by span (the Python's
 * (n_spans, n_modes) arrays in C order).
 */
#ifndef MAGLEV_GUIDEWAY_MODEL_H
#define MAGLEV_GUIDEWAY_MODEL_H

#include <stddef.h>

#define GUIDEWAY_PI 3.141592653589793 /* np.pi */
/* [s] at a communication point, a point this close before a support is beyond it */
#define SUPPORT_AHEAD_S 2e-9

/* The Python's messages as a list: check_params, build_setup. A text is cut at PROBLEM_CHARS. */
#define MAX_PROBLEMS 16
#define PROBLEM_CHARS 2048
typedef struct {
    int n;
    char text[MAX_PROBLEMS][PROBLEM_CHARS];
} Problems;
void add_problem(Problems *problems, const char *fmt, ...)
#if defined(__GNUC__)
    __attribute__((format(printf, 2, 3)))
#endif
    ;

/* GuidewayParams: the dataclass fields (SI units; defaults are the FMU's XML start values) and,
 * after guideway_params_derive, its derived values (the Python's properties). */
typedef struct {
    double span_length_m;
    int n_spans;
    int n_modes;
    double mass_per_length_kg_m;
    double first_frequency_hz;
    double damping_ratio;
    int rigid;        /* a rigid guideway has no modes: the surface is the irregularity */
    int monitor_span; /* 0-based index of the span whose midspan is monitored */
    /* derived (guideway_params_derive) */
    int modes_active;               /* 0 if rigid, else n_modes */
    double bending_stiffness_nm2;   /* EI = m (2 f1 L^2 / pi)^2 [N m^2] */
    double shape_amplitude;         /* sqrt(2/(m L)) [1/sqrt(kg)] */
    double *wavenumbers;            /* (modes_active,) n pi / L [1/m] */
    double *omega;                  /* omega_n = (n pi/L)^2 sqrt(EI/m) [rad/s] */
    double *modal_damping;          /* 2 xi omega_n [1/s] */
    double *modal_stiffness;        /* omega_n^2 [1/s^2] */
    double *midspan_sine;           /* sin(n pi / 2) */
    double *midspan_curvature_shape; /* (n pi/L)^2 phi_n(L/2) [1/(m^2 sqrt(kg))] */
} GuidewayParams;

/* GuidewayParams.from_deflection_ratio: Table 4's mass per length [kg/m] and first frequency
 * [Hz] of a span/deflection ratio; 0, or -1 and the Python's message in err. */
int from_deflection_ratio(int ratio, double *mass_per_length_kg_m, double *first_frequency_hz, char *err, size_t size);
/* check_params: one message per impossible field, appended to problems. */
void check_params(const GuidewayParams *p, Problems *problems);
/* The derived values (allocates their arrays; fields must pass check_params); 0 or -1 (memory). */
int guideway_params_derive(GuidewayParams *p);
void guideway_params_release(GuidewayParams *p);

/* --- surface irregularity ------------------------------------------------------------------ */
/* Irregularity: z_r(x) [m] and its slope, a natural cubic spline (scipy's
 * CubicSpline(bc_type="natural")) of the samples times scale, zero before start_m and faded in
 * with a half-cosine over fade_in_m, zero beyond the last sample. */
typedef struct {
    int n;          /* samples */
    double *x_m;    /* (n,) breakpoints */
    double *coef;   /* (n-1, 4) the spline's pieces, highest power first: coef[4 i + k] = PPoly.c[k, i] */
    double *dcoef;  /* (n-1, 3) its slope's pieces (PPoly.derivative), in the same block as coef */
    double scale, fade_in_m, start_m;
} Irregularity;
/* Irregularity(x_m, z_m, scale, fade_in_m, start_m): the spline coefficients from the samples
 * (irr zeroed or initialised before: what it held is released); 0, or -1 with a message (the
 * samples' problems scipy reports, or memory). */
int irregularity_init(Irregularity *irr, const double *x_m, const double *z_m, int n, double scale, double fade_in_m,
                      double start_m, char *err, size_t size);
/* Irregularity.none(): zero everywhere. */
int irregularity_none(Irregularity *irr);
void irregularity_release(Irregularity *irr);
double irregularity_end_m(const Irregularity *irr);
/* Irregularity.reference (= __call__, which is the same numbers): (z_r [m], dz_r/dx [-]) at x. */
void irregularity_eval(const Irregularity *irr, double x, double *z, double *dz);

/* read_profile_csv: a profile CSV with a header x_m and z_r_mm (or z_r_m), '#' comments.
 * Allocates *x_m and *z_m (free both); n samples. 0, or -1 with the Python's message in err. */
int read_profile_csv(const char *path, double **x_m, double **z_m, int *n, char *err, size_t size);

/* --- the active spans of a step (the Python's fast path: only the spans under the vehicle) ---- */
/* Spans a window needs to cover points spread over extent_m [m] (clipped to n_spans). */
int window_width(double extent_m, const GuidewayParams *p);
/* First span of the window of `width` spans that holds every point from x_min [m] on. */
int window_start(double x_min, int width, const GuidewayParams *p);
/* The window lo .. lo+width-1 and, after it if it is not inside, the monitored span, into spans
 * (room for width + 1); returns how many. */
int active_spans(int lo, int width, const GuidewayParams *p, int *spans);

/* Where a point x [m] is and its mode shapes there (active_shapes of one point): phi_n and, if
 * dphi is not NULL, the slopes d phi_n / dx into (modes_active,) arrays; returns the window
 * column of the point's span, clip(span - lo, 0, width - 1), or -1 off the girders (zero
 * shapes). A point less than ahead_m [m] before a support counts as on the span beyond it. */
int point_shapes(double x, double ahead_m, int lo, int width, const GuidewayParams *p, double *phi, double *dphi);

/* StepGeometry: the time-only geometry of one advance step (step_geometry): the spans it
 * integrates, the stage times of its sub-steps and the loads' shapes there. Buffers grow to the
 * largest step asked for and are kept (no allocation per step). */
typedef struct {
    int n_points, n_substeps, modes;
    double dt, h;    /* the step and its sub-step [s] */
    int lo, width;   /* the window of spans that holds the points during the step */
    int n_active;    /* the window, then the monitored span if it is not in it */
    int *spans;      /* (n_active,) */
    double *tau;     /* (n_substeps, 3) stage times 0, h/2, h of every sub-step from the step's start [s] */
    int *col;        /* (n_substeps, 3, n_points) window column of each point, -1 off the girders */
    double *phi;     /* (n_substeps, 3, n_points, modes) its mode shapes */
    double *turn;    /* (n_substeps, 3, 2) scratch: sin, cos of the first mode's angle travelled by tau */
    size_t cap_spans, cap_tau, cap_col, cap_shapes, cap_turn; /* buffer capacities [elements] */
} StepGeometry;
/* step_geometry: the geometry of a step of dt [s] in n_substeps RK4 sub-steps of points that
 * start at x0 [m] (n_points) and travel at speed_m_s. 0, or -1 (memory). */
int step_geometry(const double *x0, int n_points, double speed_m_s, double dt, const GuidewayParams *p, int n_substeps,
                  StepGeometry *g);
void step_geometry_release(StepGeometry *g);

/* PointGeometry: everything about points that depends on where they are alone (point_geometry):
 * the window that holds them, their mode shapes and the irregularity there. */
typedef struct {
    int n_points, modes;
    int lo, width;
    int *col;           /* (n_points,) window column, -1 off the girders */
    double *phi, *dphi; /* (n_points, modes) mode shapes and slopes */
    double *zr, *dzr;   /* (n_points,) irregularity [m] and its slope [-] */
    size_t cap_col, cap_zr, cap_shapes; /* buffer capacities [elements] */
} PointGeometry;
/* point_geometry of points at x [m] (n_points), the window of window_width of their spread from
 * the rearmost; ahead_m: points this close before a support take the slopes of the span beyond
 * it. 0, or -1 (memory). */
int point_geometry(const double *x, int n_points, const GuidewayParams *p, const Irregularity *irr, double ahead_m,
                   PointGeometry *g);
void point_geometry_release(PointGeometry *g);

/* Scratch room of advance, made once per parameter set (no allocation per step). */
typedef struct {
    size_t cap_modes, cap_points;
    double *q, *qd;              /* (A*N,) the active modal state */
    double *load;                /* (3, A*N) modal loads at the three stage times of a sub-step */
    double *damping, *stiffness; /* (A*N,) modal_damping, modal_stiffness repeated per span */
    double *force;               /* (n_points,) the loads at a stage time */
} GuidewayWork;
/* Room for n_spans + 1 active spans of p's modes and max_points loads. 0, or -1 (memory). */
int guideway_work_init(GuidewayWork *w, const GuidewayParams *p, int max_points);
void guideway_work_release(GuidewayWork *w);

/* modal_rates: qdd = Q - 2 xi omega qd - omega^2 q of n modes. */
void modal_rates(int n, const double *q, const double *qd, const double *modal_load, const double *damping,
                 const double *stiffness, double *qdd);
/* modal_force (active_modal_force) of the point loads force [N, down +] (n_points) with window
 * columns col and shapes phi (n_points, modes) on the window's active modes: added into load. */
void modal_force(const int *col, const double *phi, const double *force, int n_points, int modes, double *load);
/* advance: integrate the modal equations over the step of g (its RK4 sub-steps) with loads
 * force + force_rate*tau [N] moving with the points. q, qd (n_spans * modes_active) are updated
 * in place; only the active spans (the window that holds the points during the step, and the
 * monitored span) change: the others are held, as in the Python. */
void advance(double *q, double *qd, const StepGeometry *g, const double *force, const double *force_rate,
             const GuidewayParams *p, GuidewayWork *w);

/* --- the surface and the midspan ------------------------------------------------------------ */
/* active_surface (and surface() of a rigid guideway): the surface seen by the points of g moving
 * at speed_m_s, from the modal state q, qd (n_spans * modes_active): w = girder deflection +
 * irregularity [m, down +], wdot its rate [m/s], deflection the girder's alone [m] (any may be
 * NULL). */
void active_surface(const PointGeometry *g, const double *q, const double *qd, double speed_m_s, double *w, double *wdot,
                    double *deflection);
/* midspan_values: (deflection [m, down +], bending moment [N m]) at the centre of a span with
 * modal coordinates q_span (modes_active,); 0 without modes. */
void midspan_values(const double *q_span, const GuidewayParams *p, double *deflection, double *moment);

#endif
