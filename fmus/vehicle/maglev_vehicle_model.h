/* Equations of the 10-DOF EMS maglev vehicle: 16 magnets, 8 circuits (C99, libc and libm only).
 *
 * The C twin of fmus/vehicle/maglev_vehicle_model.py: the same functions under the Python
 * names with the prefix vehicle_ (vehicle_check_params, vehicle_build_matrices, ...,
 * vehicle_advance, vehicle_contact_magnets), the same conventions and the same operations, down
 * to the order of the sums in the matrix products (maglev_vehicle_model.c says why). The
 * mechanics are those of FastVehicle's kernels (response_kernel, advance_kernel, ...), which the
 * Python FMU runs (the Python's readable `respond`, `advance_reference`, ... are the same
 * equations summed another way). The prefix is not decoration: glibc exports a function `advance` (regexp.h), to
 * which an unprefixed global of that name binds in a library built without hidden visibility.
 * Nothing here knows about FMI (the messages only borrow the layer's fmu_repr_float and
 * fmu_repr_str); fmus/vehicle/maglev_vehicle_fmu.c is the FMU around it.
 *
 * Conventions (docs/equations.md): SI units, vertical displacements positive downward, deviations
 * about static equilibrium, pitch such that a body point at offset d ahead of the body centre
 * moves by z - d theta. Generalised coordinates q (10): [z_c, theta_c, z_b1..z_b4,
 * theta_b1..theta_b4]; state y (28): [q (10), qdot (10), di (8)]. Bogie 1 is the rearmost;
 * circuit c = 2 j + s (0-based) drives magnets 4 j + 2 s and 4 j + 2 s + 1 and is measured by
 * sensor c. With the constant matrices S (spring deflections), G (magnet gaps) and H (sensor
 * gaps): M qdd = -S^T (k_s S q + c_s S qd) - G^T (F - F_m0).
 */
#ifndef MAGLEV_VEHICLE_MODEL_H
#define MAGLEV_VEHICLE_MODEL_H

#include <stddef.h>

#define GRAVITY 9.81                         /* m/s^2 */
#define MU0 (4e-7 * 3.141592653589793)       /* H/m, 4e-7 * np.pi */

#define N_BOGIES 4
#define N_MAGNETS 16
#define N_CIRCUITS 8
#define N_DOF 10
#define N_SPRINGS (2 * N_BOGIES)
#define STATE_SIZE (2 * N_DOF + N_CIRCUITS) /* 28 */

/* VehicleParams (Table 3 of the paper, geometry of docs/equations.md), SI units. The defaults live in
 * the FMU's modelDescription.xml (start values), not here. */
typedef struct {
    double car_mass_kg;
    double car_pitch_inertia_kgm2;
    double bogie_mass_kg;
    double bogie_pitch_inertia_kgm2;
    double spring_stiffness_n_m; /* per air spring */
    double spring_damping_ns_m;  /* per air spring */
    double coil_turns;
    double pole_area_m2;
    double nominal_current_a; /* i0 */
    double nominal_gap_m;     /* z0 */
    double resistance_ohm;
    double bogie_offsets_m[N_BOGIES]; /* a_j */
    double spring_offsets_m[2];       /* b_i */
    double magnet_offsets_m[4];       /* e_k */
    double sensor_offsets_m[2];       /* s_s */
    const char *em_model;             /* "linear" or "nonlinear" (not owned) */
} VehicleParams;

/* VehicleMatrices: the constant matrices, all built once from the geometry. */
typedef struct {
    double mass[N_DOF];                /* diagonal of M [kg, kg m^2] */
    double spring[N_SPRINGS][N_DOF];   /* S: spring deflections z_cb = S q */
    double magnet[N_MAGNETS][N_DOF];   /* G: magnet gap deviations dz = G q - w */
    double sensor[N_CIRCUITS][N_DOF];  /* H: sensor gaps g = H q - w, sensor accelerations H qdd */
    double magnet_x_m[N_MAGNETS];      /* magnet positions ahead of the car centre [m] */
    double sensor_x_m[N_CIRCUITS];     /* sensor positions ahead of the car centre [m] */
    int magnet_circuit[N_MAGNETS];     /* the circuit that feeds each magnet */
    double stiffness[N_DOF][N_DOF];    /* S^T k_s S */
    double damping[N_DOF][N_DOF];      /* S^T c_s S */
} VehicleMatrices;

/* The sums of a matrix-vector product in the order OpenBLAS's dgemv_t kernel for Haswell/Zen
 * takes them (numpy's `@` and numba's call it for the Python FMU): see maglev_vehicle_model.c.
 * Only the non-zero entries are kept, by row and lane. */
#define GEMV_MAX_ROWS 32
#define GEMV_MAX_LANES (4 * GEMV_MAX_ROWS)
#define GEMV_MAX_TERMS 640
#define GEMV_MAX_RANK 10 /* terms in one lane: at most cols / 2 */
typedef struct {
    int rows, cols;
    int hw_fma; /* the CPU has the FMA instruction (maglev_vehicle_model.c) */
    /* The non-empty lanes, the fused ones first, each set by length (longest first). Their
     * terms are stored by rank: rank k holds the k-th term of every lane that has one, so
     * each rank is one loop without branches: count[f][k] lanes from term start[f][k], lane
     * values lane0[f] + i. */
    int count[2][GEMV_MAX_RANK], start[2][GEMV_MAX_RANK], lane0[2];
    unsigned char col[GEMV_MAX_TERMS];
    double a[GEMV_MAX_TERMS];
    /* each row's four lane values (index GEMV_MAX_LANES: an empty lane, 0) and how they add up */
    short lane[GEMV_MAX_ROWS][4];
    unsigned char two_lanes[GEMV_MAX_ROWS];
    double tail[GEMV_MAX_ROWS][3]; /* the entries of the last cols % 4 columns (summed apart) */
} Gemv;

/* FastVehicle's VehicleKernel: [G q; H q; H qdot] = gap_map [q, qdot] and
 * [qdd; H qdd] = acc_state [q, qdot] - acc_force (F - F_m0), M^-1 folded in. */
#define N_GAPS (N_MAGNETS + 2 * N_CIRCUITS) /* 32 */
#define N_ACC (N_DOF + N_CIRCUITS)          /* 18 */
typedef struct {
    double gap_map[N_GAPS][2 * N_DOF];
    double acc_state[N_ACC][2 * N_DOF];
    double acc_force[N_ACC][N_MAGNETS];
    Gemv gap_plan, state_plan, force_plan, magnet_plan; /* the last: G (16 x 10) alone */
} VehicleKernel;

/* VehicleParams with what the Python derives from it (its properties, the cached `matrices`
 * and `fast`): built once by vehicle_init, then read only, so one may serve many calls. */
typedef struct {
    VehicleParams p;  /* p.em_model is not to be used after vehicle_init (nonlinear holds it) */
    int nonlinear;
    double f0; /* static_magnet_force_n F_m0 [N] */
    double ki; /* current_stiffness_n_a k_i [N/A] */
    double kz; /* gap_stiffness_n_m k_z [N/m] */
    double L0; /* inductance_h [H] */
    VehicleMatrices m;
    VehicleKernel k;
} Vehicle;

/* VehicleResponse: everything the vehicle computes from its state and the guideway surface. */
typedef struct {
    double qdd[N_DOF];                /* accelerations of the generalised coordinates */
    double force[N_MAGNETS];          /* magnet forces [N], total (up on the bogie, down on the rail) */
    double magnet_gap[N_MAGNETS];     /* gap deviation dz at each magnet [m] */
    double sensor_gap[N_CIRCUITS];    /* gap deviation g at each sensor [m] */
    double sensor_gap_rate[N_CIRCUITS]; /* its time rate [m/s] */
    double sensor_acc[N_CIRCUITS];    /* absolute sensor acceleration, down + [m/s^2] */
} VehicleResponse;

/* VehicleInputs: the inputs held over one communication step, with rates to extrapolate the
 * surface (and the voltage) inside it: value + rate * tau. */
typedef struct {
    double voltage[N_CIRCUITS];      /* [V] */
    double voltage_rate[N_CIRCUITS]; /* [V/s], 0 = hold */
    double w_magnet[N_MAGNETS];      /* [m] */
    double wdot_magnet[N_MAGNETS];   /* [m/s] */
    double w_sensor[N_CIRCUITS];     /* [m] */
    double wdot_sensor[N_CIRCUITS];  /* [m/s] */
} VehicleInputs;

/* The derived constants of VehicleParams (its properties). */
double vehicle_static_magnet_force_n(const VehicleParams *p);
double vehicle_current_stiffness_n_a(const VehicleParams *p);
double vehicle_gap_stiffness_n_m(const VehicleParams *p);
double vehicle_inductance_h(const VehicleParams *p);

/* check_params: every impossible parameter as a readable message (the Python texts), joined
 * with "; " into out (as str(ValueError) of VehicleParams shows them; truncated to size);
 * returns how many. */
int vehicle_check_params(const VehicleParams *p, char *out, size_t size);
void vehicle_build_matrices(const VehicleParams *p, VehicleMatrices *m);
/* The Vehicle of valid parameters p (check_params first). */
void vehicle_init(Vehicle *v, const VehicleParams *p);

/* --- electromagnet --- */
void vehicle_magnet_force(const Vehicle *v, const double di_circuit[N_CIRCUITS], const double dz_magnet[N_MAGNETS],
                          double force[N_MAGNETS]);
void vehicle_magnet_force_rate(const Vehicle *v, const double di_circuit[N_CIRCUITS],
                               const double didt_circuit[N_CIRCUITS], const double dz_magnet[N_MAGNETS],
                               const double dzdot_magnet[N_MAGNETS], double force_rate[N_MAGNETS]);
void vehicle_current_rate(const Vehicle *v, const double di[N_CIRCUITS], const double gap[N_CIRCUITS],
                          const double gap_rate[N_CIRCUITS], const double dv[N_CIRCUITS], double didt[N_CIRCUITS]);

/* --- mechanics: FastVehicle's kernels (the same equations as respond, derivatives, ...) --- */
void vehicle_respond(const Vehicle *v, const double y[STATE_SIZE], const double w_magnet[N_MAGNETS],
                     const double w_sensor[N_CIRCUITS], const double wdot_sensor[N_CIRCUITS], VehicleResponse *r);
/* FastVehicle.magnet_gap: the magnet_gap of respond alone (G q - w) */
void vehicle_magnet_gap(const Vehicle *v, const double y[STATE_SIZE], const double w_magnet[N_MAGNETS],
                        double gap[N_MAGNETS]);
/* G qdot as numpy sums `m.magnet @ qd` (the state part of the magnet gap rates) */
void vehicle_magnet_qdot(const Vehicle *v, const double qd[N_DOF], double out[N_MAGNETS]);
void vehicle_derivatives(const Vehicle *v, const double y[STATE_SIZE], const VehicleResponse *r,
                         const double dv[N_CIRCUITS], double dydt[STATE_SIZE]);
/* acceleration_rate_kernel: qddd (10,) and the sensors' jerk H qddd (8,), the time derivative of
 * M qdd = -S^T (k_s S q + c_s S qd) - G^T (F - F_m0), from qdd and the force rates [N/s] */
void vehicle_acceleration_rate(const Vehicle *v, const double y[STATE_SIZE], const double qdd[N_DOF],
                               const double force_rate[N_MAGNETS], double qddd[N_DOF], double jerk[N_CIRCUITS]);
/* rates_now_kernel: (sensor gap rate, magnet force rate, sensor jerk) now, from the state, qdd,
 * the gaps, the state parts of the gap rates (H qdot, G qdot), the surface rates and dv. */
void vehicle_rates_now(const Vehicle *v, const double y[STATE_SIZE], const double qdd[N_DOF],
                       const double magnet_gap[N_MAGNETS], const double sensor_gap[N_CIRCUITS],
                       const double sensor_gap_rate_state[N_CIRCUITS], const double magnet_gap_rate_state[N_MAGNETS],
                       const double wdot_magnet[N_MAGNETS], const double wdot_sensor[N_CIRCUITS],
                       const double dv[N_CIRCUITS], double gap_rate[N_CIRCUITS], double force_rate[N_MAGNETS],
                       double acc_rate[N_CIRCUITS]);
/* advance: n_substeps RK4 steps over dt [s], the voltages and the surface on their lines
 * (advance_kernel); y_out may be y. */
void vehicle_advance(const Vehicle *v, const double y[STATE_SIZE], const VehicleInputs *u, double dt, int n_substeps,
                     double y_out[STATE_SIZE]);
/* contact_magnets: the indices (0-based, ascending) of the magnets whose total gap z0 + dz is
 * <= 0 into idx (room for N_MAGNETS; NULL: only count); returns how many. */
int vehicle_contact_magnets(const Vehicle *v, const double magnet_gap[N_MAGNETS], int *idx);

#endif
