/* quadfleet's FMU library: embedded CPython and the value buffers (see qf_core.h). */
#define _GNU_SOURCE
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <dlfcn.h>
#include <math.h>
#include <pthread.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "qf_core.h"

/* --- the Python C API, looked up at run time -------------------------------------------------------
 * Only functions of the stable ABI are used on instances (they exist in every CPython >= 3.10 with the
 * same signature); the PyConfig functions are used only to initialise the recorded interpreter, whose
 * version must then be the one these headers are from. No Py* macro that calls a function is used
 * (Py_DECREF would call _Py_Dealloc): references are released with Py_DecRef. */
#define QF_PY_FUNCTIONS(X)                                                                          \
    X(Py_IsInitialized)                                                                             \
    X(Py_GetVersion)                                                                                \
    X(PyEval_SaveThread)                                                                            \
    X(PyGILState_Ensure)                                                                            \
    X(PyGILState_Release)                                                                           \
    X(Py_IncRef)                                                                                    \
    X(Py_DecRef)                                                                                    \
    X(PyErr_Occurred)                                                                               \
    X(PyErr_Fetch)                                                                                  \
    X(PyErr_NormalizeException)                                                                     \
    X(PyErr_Clear)                                                                                  \
    X(PyObject_Str)                                                                                 \
    X(PyObject_GetAttrString)                                                                       \
    X(PyObject_CallObject)                                                                          \
    X(PyUnicode_AsUTF8)                                                                             \
    X(PyUnicode_FromString)                                                                         \
    X(PyUnicode_DecodeFSDefault)                                                                    \
    X(PyFloat_FromDouble)                                                                           \
    X(PyFloat_AsDouble)                                                                             \
    X(PyLong_FromLong)                                                                              \
    X(PyLong_FromSize_t)                                                                            \
    X(PyLong_AsLong)                                                                                \
    X(PyLong_AsVoidPtr)                                                                             \
    X(PyLong_AsSize_t)                                                                              \
    X(PyTuple_New)                                                                                  \
    X(PyTuple_SetItem)                                                                              \
    X(PyTuple_GetItem)                                                                              \
    X(PyTuple_Size)                                                                                 \
    X(PyList_Size)                                                                                  \
    X(PyList_GetItem)                                                                               \
    X(PyBytes_AsStringAndSize)                                                                      \
    X(PyEval_EvalCode)                                                                              \
    X(PyEval_GetBuiltins)                                                                           \
    X(PyDict_New)                                                                                   \
    X(PyDict_SetItemString)                                                                         \
    X(PyDict_GetItemString)                                                                         \
    X(PyObject_IsTrue)

#define QF_DECLARE(name) static __typeof__(&name) p_##name;
QF_PY_FUNCTIONS(QF_DECLARE)
static PyObject *(*p_Py_CompileString)(const char *, const char *, int);
/* optional (CPython >= 3.9 exports it): a call without an argument tuple */
static PyObject *(*p_PyObject_Vectorcall)(PyObject *, PyObject *const *, size_t, PyObject *);
/* initialisation of our own interpreter (native hosts) */
static __typeof__(&PyConfig_InitPythonConfig) p_PyConfig_InitPythonConfig;
static __typeof__(&PyConfig_SetBytesString) p_PyConfig_SetBytesString;
static __typeof__(&PyConfig_Clear) p_PyConfig_Clear;
static __typeof__(&Py_InitializeFromConfig) p_Py_InitializeFromConfig;
static __typeof__(&PyStatus_Exception) p_PyStatus_Exception;

static pthread_mutex_t qf_lock = PTHREAD_MUTEX_INITIALIZER;
static int qf_python_ready = 0;    /* 1: the table is filled and an interpreter runs */
static char qf_python_error[2048]; /* why not, once tried and failed */
static PyObject *qf_loader = NULL; /* the bootstrap function (one reference, kept for the process) */

/* The bootstrap: loads resources/quadfleet_boot.py by path (under a name from its content hash, so FMUs
 * built from the same sources share it) and asks it for a slave: (1, slave), or (0, message) for an
 * expected failure (missing runtime, damaged FMU), with the one-line message to log. */
static const char *QF_LOADER_SOURCE =
    "def _quadfleet_fmu_instantiate(resources, name, fmi_version, token, logging_on):\n"
    "    import hashlib, importlib.util, os, sys\n"
    "    path = os.path.join(resources, 'quadfleet_boot.py')\n"
    "    try:\n"
    "        with open(path, 'rb') as fh:\n"
    "            source = fh.read()\n"
    "    except OSError as exc:\n"
    "        return 0, f'quadfleet FMU: cannot read {path} ({exc.strerror}); is the resource location right?'\n"
    "    key = '_quadfleet_fmu_boot_' + hashlib.sha256(source).hexdigest()[:16]\n"
    "    module = sys.modules.get(key)\n"
    "    if module is None:\n"
    "        spec = importlib.util.spec_from_file_location(key, path)\n"
    "        module = importlib.util.module_from_spec(spec)\n"
    "        sys.modules[key] = module\n"
    "        try:\n"
    "            spec.loader.exec_module(module)\n"
    "        except BaseException:\n"
    "            del sys.modules[key]\n"
    "            raise\n"
    "    return module.instantiate(resources, name, fmi_version, token, logging_on)\n";

static void *qf_lookup(void *lib, const char *name) {
    void *f = lib ? dlsym(lib, name) : dlsym(RTLD_DEFAULT, name);
    if (!f) {
        snprintf(qf_python_error, sizeof qf_python_error, "quadfleet FMU: %s not found in %s", name,
                 lib ? "the Python library" : "the process");
    }
    return f;
}

static int qf_fill_table(void *lib) {
    qf_python_error[0] = '\0';
#define QF_LOOKUP(name)                                       \
    p_##name = (__typeof__(p_##name))qf_lookup(lib, #name);   \
    if (!p_##name) return -1;
    QF_PY_FUNCTIONS(QF_LOOKUP)
#undef QF_LOOKUP
    p_Py_CompileString = (__typeof__(p_Py_CompileString))qf_lookup(lib, "Py_CompileString");
    p_PyObject_Vectorcall = (__typeof__(p_PyObject_Vectorcall))(lib ? dlsym(lib, "PyObject_Vectorcall")
                                                                      : dlsym(RTLD_DEFAULT, "PyObject_Vectorcall"));
    return p_Py_CompileString ? 0 : -1;
}

/* resources/quadfleet_python.txt: "key=value" lines (library, executable, version), '#' comments */
static void qf_read_python_record(const char *resources, char *library, char *executable, char *version,
                                  size_t size) {
    char path[4096];
    library[0] = executable[0] = version[0] = '\0';
    snprintf(path, sizeof path, "%s/quadfleet_python.txt", resources);
    FILE *fh = fopen(path, "r");
    if (!fh) return;
    char line[4096];
    while (fgets(line, sizeof line, fh)) {
        line[strcspn(line, "\r\n")] = '\0';
        char *eq = strchr(line, '=');
        if (line[0] == '#' || !eq) continue;
        *eq = '\0';
        char *dest = strcmp(line, "library") == 0      ? library
                     : strcmp(line, "executable") == 0 ? executable
                     : strcmp(line, "version") == 0    ? version
                                                       : NULL;
        if (dest) snprintf(dest, size, "%s", eq + 1);
    }
    fclose(fh);
}

/* Start our own interpreter from libpython `library` for the environment of `executable`. */
static int qf_start_interpreter(const char *library, const char *executable, const char *version) {
    void *lib = dlopen(library, RTLD_NOW | RTLD_GLOBAL); /* global: extension modules link against it */
    if (!lib) {
        snprintf(qf_python_error, sizeof qf_python_error,
                 "quadfleet FMU: cannot load the Python library %s (%s); install Python %s there or set "
                 "QUADFLEET_FMU_LIBPYTHON",
                 library, dlerror(), version[0] ? version : PY_VERSION);
        return -1;
    }
    if (qf_fill_table(lib) != 0) return -1;
    if (p_Py_IsInitialized()) return 0; /* a Python loaded privately by the host: join it */
    char want[32];
    snprintf(want, sizeof want, "%d.%d.", PY_MAJOR_VERSION, PY_MINOR_VERSION);
    if (strncmp(p_Py_GetVersion(), want, strlen(want)) != 0) {
        snprintf(qf_python_error, sizeof qf_python_error,
                 "quadfleet FMU: %s is Python %.10s, but this FMU's library was built for Python %d.%d", library,
                 p_Py_GetVersion(), PY_MAJOR_VERSION, PY_MINOR_VERSION);
        return -1;
    }
#define QF_LOOKUP_INIT(name)                                                   \
    p_##name = (__typeof__(p_##name))qf_lookup(lib, #name);                    \
    if (!p_##name) return -1;
    QF_LOOKUP_INIT(PyConfig_InitPythonConfig)
    QF_LOOKUP_INIT(PyConfig_SetBytesString)
    QF_LOOKUP_INIT(PyConfig_Clear)
    QF_LOOKUP_INIT(Py_InitializeFromConfig)
    QF_LOOKUP_INIT(PyStatus_Exception)
#undef QF_LOOKUP_INIT
    PyConfig config;
    p_PyConfig_InitPythonConfig(&config);
    config.install_signal_handlers = 0; /* the host's signals stay the host's */
    config.parse_argv = 0;
    PyStatus status = {0};
    if (executable[0]) {
        /* the interpreter of this environment (a virtual environment: its site-packages) */
        status = p_PyConfig_SetBytesString(&config, &config.program_name, executable);
    }
    if (!p_PyStatus_Exception(status)) status = p_Py_InitializeFromConfig(&config);
    p_PyConfig_Clear(&config);
    if (p_PyStatus_Exception(status)) {
        snprintf(qf_python_error, sizeof qf_python_error,
                 "quadfleet FMU: Python %s did not start for %s: %s%s%s", library, executable[0] ? executable : "?",
                 status.func ? status.func : "", status.func ? ": " : "", status.err_msg ? status.err_msg : "?");
        return -1;
    }
    p_PyEval_SaveThread(); /* release the GIL: every call takes it with PyGILState_Ensure */
    return 0;
}

/* The interpreter for this process: the host's (a Python host), else our own, started once. */
static int qf_python(const char *resources, char *error, size_t size) {
    pthread_mutex_lock(&qf_lock);
    if (!qf_python_ready && qf_python_error[0] == '\0') {
        int rc;
        void *in_process = dlsym(RTLD_DEFAULT, "Py_IsInitialized");
        if (in_process && ((int (*)(void))in_process)()) {
            rc = qf_fill_table(NULL); /* a Python host: its interpreter */
        } else {
            char library[4096], executable[4096], version[64];
            qf_read_python_record(resources, library, executable, version, sizeof library);
            const char *lib_env = getenv("QUADFLEET_FMU_LIBPYTHON");
            const char *exe_env = getenv("QUADFLEET_FMU_PYTHON");
            if (lib_env && lib_env[0]) snprintf(library, sizeof library, "%s", lib_env);
            if (exe_env && exe_env[0]) snprintf(executable, sizeof executable, "%s", exe_env);
            if (!library[0]) {
                snprintf(qf_python_error, sizeof qf_python_error,
                         "quadfleet FMU: no Python library recorded in %s/quadfleet_python.txt; set "
                         "QUADFLEET_FMU_LIBPYTHON",
                         resources);
                rc = -1;
            } else {
                rc = qf_start_interpreter(library, executable, version);
            }
        }
        if (rc == 0) {
            PyGILState_STATE gil = p_PyGILState_Ensure();
            PyObject *code = p_Py_CompileString(QF_LOADER_SOURCE, "<quadfleet-fmu>", Py_file_input);
            PyObject *globals = code ? p_PyDict_New() : NULL;
            PyObject *result = NULL;
            if (globals && p_PyDict_SetItemString(globals, "__builtins__", p_PyEval_GetBuiltins()) == 0) {
                result = p_PyEval_EvalCode(code, globals, globals);
            }
            PyObject *fn = result ? p_PyDict_GetItemString(globals, "_quadfleet_fmu_instantiate") : NULL;
            if (fn) {
                p_Py_IncRef(fn);
                qf_loader = fn;
                qf_python_ready = 1;
            } else {
                p_PyErr_Clear();
                snprintf(qf_python_error, sizeof qf_python_error, "quadfleet FMU: the bootstrap did not compile");
            }
            if (result) p_Py_DecRef(result);
            if (globals) p_Py_DecRef(globals);
            if (code) p_Py_DecRef(code);
            p_PyGILState_Release(gil);
        }
    }
    int ok = qf_python_ready;
    if (!ok) snprintf(error, size, "%s", qf_python_error);
    pthread_mutex_unlock(&qf_lock);
    return ok ? 0 : -1;
}

/* --- logging ------------------------------------------------------------------------------------------ */
void qf_logf(qf_instance *inst, int status, const char *category, const char *fmt, ...) {
    if (!inst || !inst->log) return;
    if (status == QF_OK && !inst->logging_on) return;
    char buf[8192];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof buf, fmt, ap);
    va_end(ap);
    inst->log(inst, status, category, buf);
}

const char *qf_state_name(int state) {
    switch (state) {
        case QF_INSTANTIATED: return "Instantiated";
        case QF_INITIALIZATION: return "Initialization Mode";
        case QF_STEPPING: return "Step Mode";
        case QF_TERMINATED: return "Terminated";
        default: return "failed (after an error)";
    }
}

static const char *qf_category(int status) {
    switch (status) {
        case QF_WARNING: return "logStatusWarning";
        case QF_DISCARD: return "logStatusDiscard";
        case QF_ERROR: return "logStatusError";
        case QF_FATAL: return "logStatusFatal";
        default: return "logAll";
    }
}

/* Log the pending Python exception (with the GIL held) as one Error line; clears it. */
static void qf_log_exception(qf_instance *inst, const char *what) {
    PyObject *type = NULL, *value = NULL, *tb = NULL;
    p_PyErr_Fetch(&type, &value, &tb);
    p_PyErr_NormalizeException(&type, &value, &tb);
    PyObject *name = type ? p_PyObject_GetAttrString(type, "__name__") : NULL;
    PyObject *text = value ? p_PyObject_Str(value) : NULL;
    const char *n = name ? p_PyUnicode_AsUTF8(name) : NULL;
    const char *t = text ? p_PyUnicode_AsUTF8(text) : NULL;
    p_PyErr_Clear();
    qf_logf(inst, QF_ERROR, "logStatusError", "quadfleet FMU %s: %s: %s", what, n ? n : "exception", t ? t : "");
    if (text) p_Py_DecRef(text);
    if (name) p_Py_DecRef(name);
    if (type) p_Py_DecRef(type);
    if (value) p_Py_DecRef(value);
    if (tb) p_Py_DecRef(tb);
}

/* Log the slave's queued messages: a list of (status, category, text). GIL held. */
static void qf_drain(qf_instance *inst) {
    PyObject *fn = p_PyObject_GetAttrString((PyObject *)inst->slave, "take_messages");
    PyObject *list = fn ? p_PyObject_CallObject(fn, NULL) : NULL;
    if (fn) p_Py_DecRef(fn);
    if (!list) {
        qf_log_exception(inst, "take_messages");
        return;
    }
    Py_ssize_t n = p_PyList_Size(list);
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *item = p_PyList_GetItem(list, i); /* borrowed */
        PyObject *st = item ? p_PyTuple_GetItem(item, 0) : NULL;
        PyObject *cat = item ? p_PyTuple_GetItem(item, 1) : NULL;
        PyObject *msg = item ? p_PyTuple_GetItem(item, 2) : NULL;
        const char *c = cat ? p_PyUnicode_AsUTF8(cat) : NULL;
        const char *m = msg ? p_PyUnicode_AsUTF8(msg) : NULL;
        long s = st ? p_PyLong_AsLong(st) : QF_ERROR;
        if (!c || !m) {
            p_PyErr_Clear();
            continue;
        }
        qf_logf(inst, (int)s, c[0] ? c : qf_category((int)s), "%s", m);
    }
    p_Py_DecRef(list);
}

/* The slave's methods return an int: the FMI status in the low bits, 0x10 if messages are queued. */
static int qf_result(qf_instance *inst, PyObject *result, const char *what) {
    if (!result) {
        qf_log_exception(inst, what);
        return QF_ERROR;
    }
    long r = p_PyLong_AsLong(result);
    p_Py_DecRef(result);
    if (r == -1 && p_PyErr_Occurred()) {
        qf_log_exception(inst, what);
        return QF_ERROR;
    }
    if (r & 0x10) qf_drain(inst);
    return (int)(r & 0x0f);
}

/* Call slave.<method>(*args); `args` is a new reference (or NULL) and is released here. GIL held. */
static int qf_call(qf_instance *inst, const char *method, PyObject *args) {
    PyObject *fn = p_PyObject_GetAttrString((PyObject *)inst->slave, method);
    PyObject *result = fn ? p_PyObject_CallObject(fn, args) : NULL;
    if (fn) p_Py_DecRef(fn);
    if (args) p_Py_DecRef(args);
    return qf_result(inst, result, method);
}

/* A tuple of new references; NULL (and every item released) if any is NULL. */
static PyObject *qf_tuple(int n, PyObject **items) {
    PyObject *t = NULL;
    for (int i = 0; i < n; i++) {
        if (!items[i]) goto fail;
    }
    t = p_PyTuple_New(n);
    if (!t) goto fail;
    for (int i = 0; i < n; i++) {
        p_PyTuple_SetItem(t, i, items[i]); /* steals, also on failure */
        items[i] = NULL;
    }
    return t;
fail:
    for (int i = 0; i < n; i++) {
        if (items[i]) p_Py_DecRef(items[i]);
    }
    return NULL;
}

/* Is the interpreter still there? (a Python host may have finalised it before freeing us) */
static int qf_alive(void) { return qf_python_ready && p_Py_IsInitialized(); }

/* --- instances ------------------------------------------------------------------------------------- */
static int qf_size_at(PyObject *tables, Py_ssize_t i, size_t *out) {
    PyObject *item = p_PyTuple_GetItem(tables, i);
    if (!item) return -1;
    size_t v = p_PyLong_AsSize_t(item);
    if (v == (size_t)-1 && p_PyErr_Occurred()) return -1;
    *out = v;
    return 0;
}

static int qf_bytes_at(PyObject *tables, Py_ssize_t i, uint8_t **out, size_t *length) {
    PyObject *item = p_PyTuple_GetItem(tables, i);
    char *data;
    Py_ssize_t n;
    if (!item || p_PyBytes_AsStringAndSize(item, &data, &n) != 0) return -1;
    *out = malloc(n ? (size_t)n : 1);
    if (!*out) return -1;
    memcpy(*out, data, (size_t)n);
    *length = (size_t)n;
    return 0;
}

/* slave.c_tables(): (address, size, roles) per type, Real input block, FMI 3 variable table. GIL held. */
static int qf_read_tables(qf_instance *inst) {
    PyObject *fn = p_PyObject_GetAttrString((PyObject *)inst->slave, "c_tables");
    PyObject *tables = fn ? p_PyObject_CallObject(fn, NULL) : NULL;
    if (fn) p_Py_DecRef(fn);
    int rc = -1;
    if (!tables) goto done;
    for (int t = 0; t < QF_NTYPES; t++) {
        PyObject *address = p_PyTuple_GetItem(tables, 3 * t);
        size_t n_roles = 0;
        if (!address) goto done;
        inst->buffer[t] = p_PyLong_AsVoidPtr(address);
        if (qf_size_at(tables, 3 * t + 1, &inst->size[t]) != 0) goto done;
        if (qf_bytes_at(tables, 3 * t + 2, &inst->role[t], &n_roles) != 0) goto done;
        if (n_roles != inst->size[t]) goto done;
    }
    size_t vr = 0;
    for (int t = 0; t < QF_NTYPES; t++) {
        inst->base[t] = vr;
        vr += inst->size[t];
    }
    if (qf_size_at(tables, 12, &inst->input_begin) != 0 || qf_size_at(tables, 13, &inst->input_end) != 0) goto done;
    uint8_t *rows = NULL;
    size_t n_bytes = 0;
    if (qf_bytes_at(tables, 14, &rows, &n_bytes) != 0) goto done;
    inst->n_vars = n_bytes / (4 * sizeof(int64_t));
    inst->vars = calloc(inst->n_vars ? inst->n_vars : 1, sizeof(qf_var));
    if (!inst->vars) {
        free(rows);
        goto done;
    }
    for (size_t i = 0; i < inst->n_vars; i++) {
        int64_t row[4];
        memcpy(row, rows + i * sizeof row, sizeof row);
        inst->vars[i] = (qf_var){(int)row[0], (size_t)row[1], (size_t)row[2], (int)row[3]};
    }
    free(rows);
    inst->strings = calloc(inst->size[QF_STRING] ? inst->size[QF_STRING] : 1, sizeof(char *));
    if (!inst->strings) goto done;
    rc = 0;
done:
    if (tables) p_Py_DecRef(tables);
    if (rc != 0) {
        if (p_PyErr_Occurred()) {
            qf_log_exception(inst, "instantiation (value tables)");
        } else {
            qf_logf(inst, QF_ERROR, "logStatusError", "quadfleet FMU: the slave's value tables are inconsistent");
        }
    }
    return rc;
}

static void qf_release(qf_instance *inst) {
    if (!inst) return;
    if ((inst->slave || inst->do_step) && qf_alive()) {
        PyGILState_STATE gil = p_PyGILState_Ensure();
        if (inst->do_step) p_Py_DecRef((PyObject *)inst->do_step);
        if (inst->slave) p_Py_DecRef((PyObject *)inst->slave);
        p_PyGILState_Release(gil);
    }
    inst->do_step = inst->slave = NULL;
    for (int t = 0; t < QF_NTYPES; t++) free(inst->role[t]);
    if (inst->strings) {
        for (size_t i = 0; i < inst->size[QF_STRING]; i++) free(inst->strings[i]);
    }
    free(inst->strings);
    free(inst->vars);
    free(inst->host_callbacks);
    free(inst->name);
    free(inst);
}

qf_instance *qf_instantiate(int fmi_version, const char *name, const char *token, const char *resources,
                            int logging_on, qf_logger *log, void *host_env, void *host_callbacks,
                            void *host_log) {
    qf_instance *inst = calloc(1, sizeof *inst);
    if (!inst) {
        free(host_callbacks);
        return NULL;
    }
    inst->fmi_version = fmi_version;
    inst->name = strdup(name ? name : "");
    inst->log = log;
    inst->host_env = host_env;
    inst->host_callbacks = host_callbacks;
    inst->host_log = host_log;
    inst->logging_on = logging_on;
    inst->state = QF_INSTANTIATED;
    if (!inst->name) goto fail_nopy;
    if (!resources) {
        qf_logf(inst, QF_ERROR, "logStatusError", "quadfleet FMU: no resource location given (the FMU's "
                                                  "resources folder holds its Python code)");
        goto fail_nopy;
    }
    char error[2048];
    if (qf_python(resources, error, sizeof error) != 0) {
        qf_logf(inst, QF_ERROR, "logStatusError", "%s", error);
        goto fail_nopy;
    }
    PyGILState_STATE gil = p_PyGILState_Ensure();
    PyObject *items[5] = {p_PyUnicode_DecodeFSDefault(resources), p_PyUnicode_FromString(inst->name),
                          p_PyLong_FromLong(fmi_version), p_PyUnicode_FromString(token ? token : ""),
                          p_PyLong_FromLong(logging_on ? 1 : 0)};
    PyObject *args = qf_tuple(5, items);
    PyObject *result = args ? p_PyObject_CallObject(qf_loader, args) : NULL;
    if (args) p_Py_DecRef(args);
    PyObject *ok = result ? p_PyTuple_GetItem(result, 0) : NULL; /* borrowed */
    PyObject *value = ok ? p_PyTuple_GetItem(result, 1) : NULL;
    if (!value) {
        qf_log_exception(inst, "instantiation");
        if (result) p_Py_DecRef(result);
        goto fail;
    }
    if (!p_PyObject_IsTrue(ok)) { /* the reason it could not instantiate */
        const char *message = p_PyUnicode_AsUTF8(value);
        qf_logf(inst, QF_ERROR, "logStatusError", "%s", message ? message : "quadfleet FMU: instantiation failed");
        p_PyErr_Clear();
        p_Py_DecRef(result);
        goto fail;
    }
    p_Py_IncRef(value);
    p_Py_DecRef(result);
    PyObject *slave = value;
    inst->slave = slave;
    if (qf_read_tables(inst) != 0) goto fail;
    qf_drain(inst); /* (warnings of the runtime check) */
    p_PyGILState_Release(gil);
    return inst;
fail:
    p_PyGILState_Release(gil);
fail_nopy:
    qf_release(inst); /* releases the slave (if any) exactly once, with the GIL */
    return NULL;
}

void qf_free(qf_instance *inst) { qf_release(inst); }

/* --- lifecycle ------------------------------------------------------------------------------------------ */
/* inst->do_step = slave.step_function(): the component's own do_step where nothing needs copying (the
 * component works on the buffers), else the slave's. Called after every lifecycle change. GIL held. */
static int qf_renew_step(qf_instance *inst, int st) {
    if (inst->do_step) p_Py_DecRef((PyObject *)inst->do_step);
    PyObject *fn = p_PyObject_GetAttrString((PyObject *)inst->slave, "step_function");
    inst->do_step = fn ? p_PyObject_CallObject(fn, NULL) : NULL;
    if (fn) p_Py_DecRef(fn);
    if (!inst->do_step) {
        qf_log_exception(inst, "step_function");
        return QF_ERROR;
    }
    return st;
}

int qf_enter_initialization(qf_instance *inst) {
    PyGILState_STATE gil = p_PyGILState_Ensure();
    PyObject *items[2] = {p_PyFloat_FromDouble(inst->start_time), p_PyLong_FromLong(inst->dirty)};
    int st = qf_call(inst, "enter_initialization_mode", qf_tuple(2, items));
    p_PyGILState_Release(gil);
    if (st <= QF_WARNING) {
        inst->dirty = 0;
        inst->time = inst->start_time;
        inst->state = QF_INITIALIZATION;
    }
    return st;
}

int qf_exit_initialization(qf_instance *inst) {
    PyGILState_STATE gil = p_PyGILState_Ensure();
    PyObject *items[1] = {p_PyLong_FromLong(inst->dirty)};
    int st = qf_call(inst, "exit_initialization_mode", qf_tuple(1, items));
    if (st <= QF_WARNING) st = qf_renew_step(inst, st);
    p_PyGILState_Release(gil);
    if (st <= QF_WARNING) {
        inst->dirty = 0;
        inst->state = QF_STEPPING;
    }
    return st;
}

int qf_do_step(qf_instance *inst, double t, double h) {
    if (inst->state != QF_STEPPING) {
        qf_logf(inst, QF_ERROR, "logStatusError", "quadfleet FMU %s: doStep is not allowed in %s%s", inst->name,
                qf_state_name(inst->state),
                inst->state == QF_FAILED ? ": reset the instance or restore a saved FMU state" : "");
        return QF_ERROR;
    }
    if (!(isfinite(t) && isfinite(h) && h > 0.0)) {
        qf_logf(inst, QF_ERROR, "logStatusError",
                "quadfleet FMU %s: doStep(currentCommunicationPoint = %g, communicationStepSize = %g): the step "
                "size must be finite and > 0",
                inst->name, t, h);
        return QF_ERROR;
    }
    const double *real = inst->buffer[QF_REAL];
    int finite = 1;
    for (size_t i = inst->input_begin; i < inst->input_end; i++) finite &= isfinite(real[i]) != 0;
    PyGILState_STATE gil = p_PyGILState_Ensure();
    int st;
    if (!finite) { /* rejected before the component sees it: the slave names the inputs */
        PyObject *items[1] = {p_PyFloat_FromDouble(t)};
        st = qf_call(inst, "reject_non_finite_inputs", qf_tuple(1, items));
        p_PyGILState_Release(gil);
        return st > QF_ERROR ? st : QF_ERROR; /* the instance is unchanged: it may step again */
    }
    PyObject *targ = p_PyFloat_FromDouble(t), *harg = p_PyFloat_FromDouble(h), *result = NULL;
    if (targ && harg) {
        if (p_PyObject_Vectorcall) {
            PyObject *argv[2] = {targ, harg};
            result = p_PyObject_Vectorcall((PyObject *)inst->do_step, argv, 2, NULL);
        } else {
            PyObject *items[2] = {targ, harg};
            p_Py_IncRef(targ);
            p_Py_IncRef(harg);
            PyObject *args = qf_tuple(2, items);
            result = args ? p_PyObject_CallObject((PyObject *)inst->do_step, args) : NULL;
            if (args) p_Py_DecRef(args);
        }
    }
    if (result) {
        p_Py_DecRef(result);
        st = QF_OK;
    } else { /* the component raised: the slave logs it (readable line and report) */
        PyObject *type = NULL, *value = NULL, *tb = NULL;
        p_PyErr_Fetch(&type, &value, &tb);
        p_PyErr_NormalizeException(&type, &value, &tb);
        if (tb) p_Py_DecRef(tb);
        if (type) p_Py_DecRef(type);
        if (value) {
            PyObject *items[2] = {value, targ};
            p_Py_IncRef(targ);
            st = qf_call(inst, "step_failed", qf_tuple(2, items)); /* steals value */
            if (st <= QF_WARNING) st = QF_ERROR;
        } else {
            qf_logf(inst, QF_ERROR, "logStatusError", "quadfleet FMU %s: doStep failed (no exception)", inst->name);
            st = QF_ERROR;
        }
    }
    if (targ) p_Py_DecRef(targ);
    if (harg) p_Py_DecRef(harg);
    p_PyGILState_Release(gil);
    if (st <= QF_WARNING) {
        inst->time = t + h;
    } else {
        inst->state = QF_FAILED;
    }
    return st;
}

int qf_terminate(qf_instance *inst) {
    PyGILState_STATE gil = p_PyGILState_Ensure();
    int st = qf_call(inst, "terminate", NULL);
    p_PyGILState_Release(gil);
    inst->state = QF_TERMINATED;
    return st;
}

int qf_reset(qf_instance *inst) {
    PyGILState_STATE gil = p_PyGILState_Ensure();
    int st = qf_call(inst, "reset", NULL);
    if (inst->do_step) p_Py_DecRef((PyObject *)inst->do_step);
    inst->do_step = NULL; /* (no step before initialisation) */
    p_PyGILState_Release(gil);
    if (st <= QF_WARNING) {
        inst->state = QF_INSTANTIATED;
        inst->dirty = 0;
        inst->start_time = inst->time = 0.0;
    }
    return st;
}

/* --- values --------------------------------------------------------------------------------------------- */
int qf_check_write(qf_instance *inst, const char *fname, int type, size_t index) {
    int role = inst->role[type][index];
    if (role == QF_INPUT) {
        if (inst->state == QF_TERMINATED) {
            qf_logf(inst, QF_ERROR, "logStatusError", "quadfleet FMU %s: %s: inputs cannot be set in %s", inst->name,
                    fname, qf_state_name(inst->state));
            return QF_ERROR;
        }
        return QF_OK;
    }
    if (role == QF_PARAMETER) {
        if (inst->state != QF_INSTANTIATED && inst->state != QF_INITIALIZATION) {
            qf_logf(inst, QF_ERROR, "logStatusError",
                    "quadfleet FMU %s: %s: parameters are fixed after initialisation (now in %s)", inst->name, fname,
                    qf_state_name(inst->state));
            return QF_ERROR;
        }
        inst->dirty = 1;
        return QF_OK;
    }
    qf_logf(inst, QF_ERROR, "logStatusError", "quadfleet FMU %s: %s: %s cannot be set", inst->name, fname,
            role == QF_OUTPUT ? "an output" : "a constant");
    return QF_ERROR;
}

int qf_get_string(qf_instance *inst, size_t index, const char **value) {
    PyGILState_STATE gil = p_PyGILState_Ensure();
    PyObject *fn = p_PyObject_GetAttrString((PyObject *)inst->slave, "get_string");
    PyObject *items[1] = {p_PyLong_FromSize_t(index)};
    PyObject *args = qf_tuple(1, items);
    PyObject *result = fn && args ? p_PyObject_CallObject(fn, args) : NULL;
    if (fn) p_Py_DecRef(fn);
    if (args) p_Py_DecRef(args);
    const char *text = result ? p_PyUnicode_AsUTF8(result) : NULL;
    int st = QF_OK;
    if (!text) {
        qf_log_exception(inst, "getString");
        st = QF_ERROR;
    } else {
        char *copy = strdup(text);
        if (!copy) {
            st = QF_ERROR;
        } else {
            free(inst->strings[index]);
            inst->strings[index] = copy; /* valid until the next get of this element or freeInstance */
            *value = copy;
        }
    }
    if (result) p_Py_DecRef(result);
    p_PyGILState_Release(gil);
    return st;
}

int qf_set_string(qf_instance *inst, size_t index, const char *value) {
    PyGILState_STATE gil = p_PyGILState_Ensure();
    PyObject *items[2] = {p_PyLong_FromSize_t(index), p_PyUnicode_FromString(value ? value : "")};
    int st = qf_call(inst, "set_string", qf_tuple(2, items));
    p_PyGILState_Release(gil);
    return st;
}

/* --- FMU states ----------------------------------------------------------------------------------------- */
int qf_get_state(qf_instance *inst, qf_state **state) {
    if (!state) return QF_ERROR;
    PyGILState_STATE gil = p_PyGILState_Ensure();
    PyObject *fn = p_PyObject_GetAttrString((PyObject *)inst->slave, "get_state");
    PyObject *snapshot = fn ? p_PyObject_CallObject(fn, NULL) : NULL;
    if (fn) p_Py_DecRef(fn);
    int st = QF_OK;
    if (!snapshot) {
        qf_log_exception(inst, "getFMUState");
        st = QF_ERROR;
    } else if (*state) { /* FMI: an existing state is overwritten */
        p_Py_DecRef((PyObject *)(*state)->snapshot);
        (*state)->snapshot = snapshot;
    } else {
        *state = malloc(sizeof **state);
        if (*state) {
            (*state)->snapshot = snapshot;
        } else {
            p_Py_DecRef(snapshot);
            st = QF_ERROR;
        }
    }
    if (st == QF_OK) {
        (*state)->state = inst->state;
        (*state)->time = inst->time;
    }
    p_PyGILState_Release(gil);
    return st;
}

int qf_set_state(qf_instance *inst, qf_state *state) {
    if (!state) return QF_ERROR;
    PyGILState_STATE gil = p_PyGILState_Ensure();
    p_Py_IncRef((PyObject *)state->snapshot); /* the call's argument tuple steals one reference */
    PyObject *items[1] = {(PyObject *)state->snapshot};
    int st = qf_call(inst, "set_state", qf_tuple(1, items));
    if (st <= QF_WARNING && state->state == QF_STEPPING) st = qf_renew_step(inst, st);
    p_PyGILState_Release(gil);
    if (st <= QF_WARNING) {
        inst->state = state->state;
        inst->time = state->time;
    }
    return st;
}

int qf_free_state(qf_instance *inst, qf_state **state) {
    (void)inst;
    if (!state || !*state) return QF_OK;
    if (qf_alive()) {
        PyGILState_STATE gil = p_PyGILState_Ensure();
        p_Py_DecRef((PyObject *)(*state)->snapshot);
        p_PyGILState_Release(gil);
    }
    free(*state);
    *state = NULL;
    return QF_OK;
}

/* --- resource location -------------------------------------------------------------------------------- */
static int qf_hex(int c) {
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    return -1;
}

char *qf_resource_path(const char *location) {
    if (!location || !location[0]) return NULL;
    const char *p = location;
    int uri = strncmp(p, "file:", 5) == 0;
    if (uri) {
        p += 5;
        if (strncmp(p, "///", 3) == 0) {
            p += 2; /* file:///path */
        } else if (strncmp(p, "//localhost/", 12) == 0) {
            p += 11;
        } else if (strncmp(p, "//", 2) == 0) {
            return NULL; /* a remote host */
        }
    }
    size_t n = strlen(p);
    char *out = malloc(n + 1);
    if (!out) return NULL;
    size_t k = 0;
    for (size_t i = 0; i < n; i++) {
        if (uri && p[i] == '%' && i + 2 < n && qf_hex(p[i + 1]) >= 0 && qf_hex(p[i + 2]) >= 0) {
            out[k++] = (char)(qf_hex(p[i + 1]) * 16 + qf_hex(p[i + 2]));
            i += 2;
        } else {
            out[k++] = p[i];
        }
    }
    while (k > 1 && out[k - 1] == '/') k--;
    out[k] = '\0';
    return out;
}
