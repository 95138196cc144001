/* quadfleet's FMU library: the FMI-version-independent core (embedded CPython, the value buffers).
 *
 * The FMI 2.0 (qf_fmi2.c) and FMI 3.0 (qf_fmi3.c) entry points are thin layers over this core, which
 *
 * - finds the Python interpreter: the host's own when the host is a Python process (its symbols are
 *   visible in the process), else the libpython recorded in the FMU (resources/quadfleet_python.txt,
 *   overridable with QUADFLEET_FMU_LIBPYTHON / QUADFLEET_FMU_PYTHON), loaded with dlopen and initialised
 *   once per process without signal handlers. Every Python function is called through a pointer looked
 *   up with dlsym, so the library has no undefined Py* symbol and no link-time dependency on libpython;
 * - never finalises an interpreter and is linked with -z nodelete, so nothing it handed to Python ever
 *   points into unmapped code and no exit-time destructor runs;
 * - holds the GIL (PyGILState_Ensure / Release) around every call into Python, and only there;
 * - owns one reference to the instance's Python slave (resources/quadfleet_adapter.py, class Slave) and
 *   releases it exactly once, in qf_free; every error path releases what it acquired before returning;
 * - reads and writes the numeric values without Python: the slave's value buffers (numpy arrays it
 *   keeps alive) are shared with the library by address, so Get/Set of Real, Integer and Boolean values
 *   are plain memory copies, and a doStep is one Python call.
 */
#ifndef QF_CORE_H
#define QF_CORE_H

#include <stddef.h>
#include <stdint.h>

/* value types and roles as the slave reports them (adapter.py: FMI_TYPES, C_ROLES) */
enum { QF_REAL = 0, QF_INTEGER = 1, QF_BOOLEAN = 2, QF_STRING = 3, QF_NTYPES = 4 };
enum { QF_INPUT = 0, QF_OUTPUT = 1, QF_PARAMETER = 2, QF_CONSTANT = 3, QF_INDEPENDENT = 4 };
/* FMI status codes (the same numbers in FMI 2.0 and 3.0) */
enum { QF_OK = 0, QF_WARNING = 1, QF_DISCARD = 2, QF_ERROR = 3, QF_FATAL = 4 };
/* lifecycle */
enum { QF_INSTANTIATED, QF_INITIALIZATION, QF_STEPPING, QF_TERMINATED, QF_FAILED };

typedef struct {
    int type;
    size_t offset;
    size_t count;
    int role;
} qf_var;

typedef struct qf_instance qf_instance;
typedef void qf_logger(qf_instance *inst, int status, const char *category, const char *message);

struct qf_instance {
    int fmi_version;
    char *name;
    qf_logger *log;
    void *host_env;      /* FMI 3: instanceEnvironment */
    void *host_callbacks; /* FMI 2: a copy of fmi2CallbackFunctions */
    void *host_log;      /* FMI 3: the logMessage callback */
    int logging_on;
    int state;
    int dirty; /* a parameter was set since the component was last built */
    double start_time;
    double time;
    void *slave;   /* PyObject*: the Python slave (owned) */
    void *do_step; /* PyObject*: what one step calls, slave.step_function() (owned; renewed by the lifecycle) */
    /* the slave's buffers (owned by the slave), and per element its role (owned here) */
    void *buffer[QF_NTYPES];
    size_t size[QF_NTYPES];
    uint8_t *role[QF_NTYPES];
    size_t base[QF_NTYPES]; /* FMI 2: value reference of element 0 of each type */
    size_t input_begin, input_end; /* the Real inputs: one block of the Real buffer */
    /* FMI 3: one variable per value reference */
    qf_var *vars;
    size_t n_vars;
    char **strings; /* the last value handed out per String element (owned here) */
};

/* an FMU state: the slave's snapshot (PyObject*, owned) and the lifecycle state it was taken in */
typedef struct {
    void *snapshot;
    int state;
    double time;
} qf_state;

qf_instance *qf_instantiate(int fmi_version, const char *name, const char *token, const char *resources,
                            int logging_on, qf_logger *log, void *host_env, void *host_callbacks,
                            void *host_log);
void qf_free(qf_instance *inst);
void qf_logf(qf_instance *inst, int status, const char *category, const char *fmt, ...)
    __attribute__((format(printf, 4, 5)));
const char *qf_state_name(int state);

int qf_enter_initialization(qf_instance *inst);
int qf_exit_initialization(qf_instance *inst);
int qf_do_step(qf_instance *inst, double t, double h);
int qf_terminate(qf_instance *inst);
int qf_reset(qf_instance *inst);

/* writability of one element for the caller's function (fname names it in the log) */
int qf_check_write(qf_instance *inst, const char *fname, int type, size_t index);
int qf_get_string(qf_instance *inst, size_t index, const char **value);
int qf_set_string(qf_instance *inst, size_t index, const char *value);

int qf_get_state(qf_instance *inst, qf_state **state);
int qf_set_state(qf_instance *inst, qf_state *state);
int qf_free_state(qf_instance *inst, qf_state **state);

/* "file:///a/b%20c/resources" (FMI 2) or a plain path (FMI 3) -> a malloc'd path without trailing '/' */
char *qf_resource_path(const char *location);

#endif
