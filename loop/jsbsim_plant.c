/*
 * JSBSim stepped from C: the physics steps, the truth reads and the surface commands of
 * fastrot.glider.JSBSimGlider, without a trip through Python for each.
 *
 * The jsbsim wheel ships no headers, but its module exports JSBSim's C++ members, and its Python
 * objects hold the C++ pointers: fastrot/glider.py finds FGFDMExec::Run(),
 * SGPropertyNode::getDoubleValue() and SGPropertyNode::setDoubleValue(double) among the module's
 * symbols, the FGFDMExec and the property nodes in its Python objects, and checks the lot against
 * the Python API before it flies on them (JSBSimGlider says how). A non-static member function is called, under the Itanium C++ ABI of
 * Linux and macOS, as a function of its object's address followed by its arguments.
 *
 * The truth is fastrot.plant.Truth.values, in fastrot.plant.TRUTH_LAYOUT's order, evaluated with
 * the operations of JSBSimGlider._read_truth in the same order (tests/test_glider.py checks the two
 * agree to the bit).
 */
#include <math.h>
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#define EXPORT __attribute__((visibility("default")))

typedef bool (*RunFunction)(void *fdm);                  /* JSBSim::FGFDMExec::Run()             */
typedef double (*GetDoubleFunction)(const void *node);  /* SGPropertyNode::getDoubleValue() const */
typedef bool (*SetDoubleFunction)(void *node, double value); /* SGPropertyNode::setDoubleValue(double) */

/* The properties read per truth, in JSBSimGlider's _READ_PROPERTIES order. */
enum {
    P, Q, R, P_DOT, Q_DOT, R_DOT, FORCE_X, FORCE_Y, FORCE_Z, V_NORTH, V_EAST, V_DOWN, LATITUDE,
    LONGITUDE, ALTITUDE, HEIGHT_FT, AIRSPEED_FPS, ALPHA, BETA, SIM_TIME, ROLL, PITCH, YAW,
    READ_COUNT
};
#define TRUTH_SIZE 31

/* fastrot.plant.PlantStatus, as numbers */
#define RUNNING 0
#define GROUND_IMPACT 1
#define DIVERGED 2

/* fastrot.glider._JSBSimPlant mirrors this struct (fastrot_jsbsim_plant_size checks the two agree). */
typedef struct {
    RunFunction run;
    GetDoubleFunction getDouble;
    SetDoubleFunction setDouble;
    void *fdm;
    const void *nodes[READ_COUNT];
    void *controlNodes[3];  /* fcs/aileron-cmd-norm, fcs/elevator-cmd-norm, fcs/rudder-cmd-norm */
    double dt;            /* physics step, s */
    int64_t steps;        /* physics steps run */
    int64_t status;
    double startLatitude, startLongitude, startAltitude; /* rad, rad, m */
    double radiusNorth, radiusEastScaled;                /* m per rad of latitude, of longitude */
    double truthScale[TRUTH_SIZE];                       /* JSBSim's units -> SI, per truth value */
    double feet, maxAirspeed, maxBodyRate;               /* m per ft, m/s, rad/s */
    double simTime;       /* JSBSim's clock at the last truth, s */
} JSBSimPlant;

EXPORT size_t fastrot_jsbsim_plant_size(void) { return sizeof(JSBSimPlant); }

/* Read the truth into `truth` and update the status. */
EXPORT void fastrot_jsbsim_read_truth(JSBSimPlant *plant, double *truth) {
    double raw[READ_COUNT];
    double sum = 0.0;
    for (int i = 0; i < READ_COUNT; ++i) {
        raw[i] = plant->getDouble(plant->nodes[i]);
        sum += raw[i];
    }
    plant->simTime = raw[SIM_TIME];
    /* the body -> NED rotation of the aerospace ZYX Euler angles (rotation_ned_from_body) */
    const double cr = cos(raw[ROLL]), sr = sin(raw[ROLL]);
    const double cp = cos(raw[PITCH]), sp = sin(raw[PITCH]);
    const double cy = cos(raw[YAW]), sy = sin(raw[YAW]);
    const double values[TRUTH_SIZE] = {
        cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy,
        cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy,
        -sp, sr * cp, cr * cp,
        raw[P], raw[Q], raw[R], raw[P_DOT], raw[Q_DOT], raw[R_DOT],
        raw[FORCE_X], raw[FORCE_Y], raw[FORCE_Z], raw[V_NORTH], raw[V_EAST], raw[V_DOWN],
        (raw[LATITUDE] - plant->startLatitude) * plant->radiusNorth,
        (raw[LONGITUDE] - plant->startLongitude) * plant->radiusEastScaled,
        plant->startAltitude - raw[ALTITUDE],
        raw[LATITUDE], raw[LONGITUDE], raw[ALTITUDE], raw[HEIGHT_FT], raw[AIRSPEED_FPS], raw[ALPHA], raw[BETA],
    };
    for (int i = 0; i < TRUTH_SIZE; ++i) truth[i] = values[i] * plant->truthScale[i];
    const double rate = fmax(fabs(raw[P]), fmax(fabs(raw[Q]), fabs(raw[R])));
    if (!isfinite(sum) || raw[AIRSPEED_FPS] * plant->feet > plant->maxAirspeed || rate > plant->maxBodyRate) {
        plant->status = DIVERGED;
    } else if (raw[HEIGHT_FT] <= 0.0) {
        plant->status = GROUND_IMPACT;
    }
}

/* JSBSimGlider.advance: whole physics steps up to `time` (s), stopping at the step where the
 * ground is hit; then the truth. Nothing once the plant has stopped. Returns the status. */
EXPORT int fastrot_jsbsim_advance(JSBSimPlant *plant, double time, double *truth) {
    if (plant->status != RUNNING) return (int)plant->status;
    const int64_t target = (int64_t)floor(time / plant->dt + 1e-9);
    if (target <= plant->steps) return (int)plant->status;
    const void *height = plant->nodes[HEIGHT_FT];
    while (plant->steps < target) {
        plant->run(plant->fdm);
        ++plant->steps;
        /* checked every step so the run ends at the impact, not up to an IMU period later */
        if (!(plant->getDouble(height) > 0.0)) break; /* also catches NaN */
    }
    fastrot_jsbsim_read_truth(plant, truth);
    return (int)plant->status;
}

/* JSBSimGlider.set_controls for commands already known to be within [-1, 1]: aileron, elevator
 * (nose up positive; JSBSim's is nose down) and rudder. */
EXPORT void fastrot_jsbsim_set_controls(JSBSimPlant *plant, const double commands[3]) {
    plant->setDouble(plant->controlNodes[0], commands[0]);
    plant->setDouble(plant->controlNodes[1], -commands[1]);
    plant->setDouble(plant->controlNodes[2], commands[2]);
}
