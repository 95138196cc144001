/* A minimal native FMI 2.0 / 3.0 co-simulation host, for the FMU tests (tests/test_fmu_native.py).
 *
 * It is what a C/C++ tool (libcosim's command-line tool, OMSimulator, ...) does with an FMU, and nothing
 * of Python: dlopen the FMU's shared library, instantiate, initialise, step, read some outputs, terminate,
 * free the instance, dlclose the library, exit. Compiled by the test with the system compiler against the
 * FMI headers that fmpy ships.
 *
 *   fmi_host VERSION UNZIPDIR MODEL_IDENTIFIER GUID STOP STEP [--repeat K] [--set VR=VALUE ...] [READ ...]
 *
 * VERSION is 2 or 3; GUID the guid (FMI 2) or instantiationToken (FMI 3); ``--set`` sets a Real (FMI 2) or
 * scalar Float64 (FMI 3) before initialisation; every READ is read at the end and printed as one line
 * "VR v1 v2 ..." with 17 significant digits: FMI 2 "VR" or "FIRST-LAST" (each Real in the range, a line
 * each), FMI 3 "VR:COUNT" (the COUNT values of the array variable VR). ``--repeat K`` runs the whole
 * instantiate ... free cycle K times with one library handle.
 * Exit code: 0 when every call returned OK (or Warning), 1 when a call failed, 2 for a usage or loading
 * error. Log messages of the FMU go to stderr.
 */
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "fmi3Functions.h"

#define MAX_VARS 4096

static int failures = 0;

static void logger2(fmi2ComponentEnvironment env, fmi2String instance, fmi2Status status, fmi2String category,
                 fmi2String message, ...) {
    (void)env;
    char buf[4096];
    va_list ap;
    va_start(ap, message);
    vsnprintf(buf, sizeof buf, message ? message : "", ap);
    va_end(ap);
    fprintf(stderr, "[fmi2 %s status=%d %s] %s\n", instance ? instance : "?", (int)status, category ? category : "",
            buf);
}

static void logger3(fmi3InstanceEnvironment env, fmi3Status status, fmi3String category, fmi3String message) {
    (void)env;
    fprintf(stderr, "[fmi3 status=%d %s] %s\n", (int)status, category ? category : "", message ? message : "");
}

static void *sym(void *lib, const char *name) {
    void *f = dlsym(lib, name);
    if (!f) {
        fprintf(stderr, "fmi_host: %s not found: %s\n", name, dlerror());
        exit(2);
    }
    return f;
}

#define CHECK(call)                                                                                \
    do {                                                                                           \
        int st_ = (int)(call);                                                                     \
        if (st_ > 1) {                                                                             \
            fprintf(stderr, "fmi_host: %s returned status %d\n", #call, st_);                      \
            failures++;                                                                            \
            goto done;                                                                             \
        }                                                                                          \
    } while (0)

typedef struct {
    unsigned vr;
    double value;
} Setting;

typedef struct {
    unsigned vr;
    size_t count;
} Reading;

static int run2(void *lib, const char *unzip, const char *guid, double stop, double step, Setting *sets, int nsets,
                Reading *reads, int nreads) {
    fmi2InstantiateTYPE *instantiate = (fmi2InstantiateTYPE *)sym(lib, "fmi2Instantiate");
    fmi2FreeInstanceTYPE *free_instance = (fmi2FreeInstanceTYPE *)sym(lib, "fmi2FreeInstance");
    fmi2SetupExperimentTYPE *setup = (fmi2SetupExperimentTYPE *)sym(lib, "fmi2SetupExperiment");
    fmi2EnterInitializationModeTYPE *enter = (fmi2EnterInitializationModeTYPE *)sym(lib, "fmi2EnterInitializationMode");
    fmi2ExitInitializationModeTYPE *exit_ = (fmi2ExitInitializationModeTYPE *)sym(lib, "fmi2ExitInitializationMode");
    fmi2DoStepTYPE *do_step = (fmi2DoStepTYPE *)sym(lib, "fmi2DoStep");
    fmi2SetRealTYPE *set_real = (fmi2SetRealTYPE *)sym(lib, "fmi2SetReal");
    fmi2GetRealTYPE *get_real = (fmi2GetRealTYPE *)sym(lib, "fmi2GetReal");
    fmi2TerminateTYPE *terminate = (fmi2TerminateTYPE *)sym(lib, "fmi2Terminate");
    fmi2GetVersionTYPE *version = (fmi2GetVersionTYPE *)sym(lib, "fmi2GetVersion");
    if (strcmp(version(), "2.0") != 0) {
        fprintf(stderr, "fmi_host: fmi2GetVersion() = %s\n", version());
        return 1;
    }
    char location[4096];
    snprintf(location, sizeof location, "file://%s/resources", unzip);
    fmi2CallbackFunctions callbacks = {logger2, calloc, free, NULL, NULL};
    fmi2Component c = instantiate("host", fmi2CoSimulation, guid, location, &callbacks, fmi2False, fmi2False);
    if (!c) {
        fprintf(stderr, "fmi_host: fmi2Instantiate returned NULL\n");
        return 1;
    }
    for (int i = 0; i < nsets; i++) CHECK(set_real(c, &sets[i].vr, 1, &sets[i].value));
    CHECK(setup(c, fmi2False, 0.0, 0.0, fmi2True, stop));
    CHECK(enter(c));
    CHECK(exit_(c));
    long n = (long)(stop / step + 0.5);
    for (long k = 0; k < n; k++) CHECK(do_step(c, k * step, step, fmi2True));
    for (int i = 0; i < nreads; i++) {
        double v;
        CHECK(get_real(c, &reads[i].vr, 1, &v));
        printf("%u %.17g\n", reads[i].vr, v);
    }
    CHECK(terminate(c));
done:
    free_instance(c);
    return failures ? 1 : 0;
}

static int run3(void *lib, const char *unzip, const char *token, double stop, double step, Setting *sets, int nsets,
                Reading *reads, int nreads) {
    fmi3InstantiateCoSimulationTYPE *instantiate =
        (fmi3InstantiateCoSimulationTYPE *)sym(lib, "fmi3InstantiateCoSimulation");
    fmi3FreeInstanceTYPE *free_instance = (fmi3FreeInstanceTYPE *)sym(lib, "fmi3FreeInstance");
    fmi3EnterInitializationModeTYPE *enter = (fmi3EnterInitializationModeTYPE *)sym(lib, "fmi3EnterInitializationMode");
    fmi3ExitInitializationModeTYPE *exit_ = (fmi3ExitInitializationModeTYPE *)sym(lib, "fmi3ExitInitializationMode");
    fmi3DoStepTYPE *do_step = (fmi3DoStepTYPE *)sym(lib, "fmi3DoStep");
    fmi3SetFloat64TYPE *set_f64 = (fmi3SetFloat64TYPE *)sym(lib, "fmi3SetFloat64");
    fmi3GetFloat64TYPE *get_f64 = (fmi3GetFloat64TYPE *)sym(lib, "fmi3GetFloat64");
    fmi3TerminateTYPE *terminate = (fmi3TerminateTYPE *)sym(lib, "fmi3Terminate");
    fmi3GetVersionTYPE *version = (fmi3GetVersionTYPE *)sym(lib, "fmi3GetVersion");
    if (strncmp(version(), "3.", 2) != 0) {
        fprintf(stderr, "fmi_host: fmi3GetVersion() = %s\n", version());
        return 1;
    }
    char location[4096];
    snprintf(location, sizeof location, "%s/resources/", unzip);
    fmi3Instance c = instantiate("host", token, location, fmi3False, fmi3False, fmi3False, fmi3False, NULL, 0, NULL,
                                 logger3, NULL);
    if (!c) {
        fprintf(stderr, "fmi_host: fmi3InstantiateCoSimulation returned NULL\n");
        return 1;
    }
    for (int i = 0; i < nsets; i++) CHECK(set_f64(c, &sets[i].vr, 1, &sets[i].value, 1));
    CHECK(enter(c, fmi3False, 0.0, 0.0, fmi3True, stop));
    CHECK(exit_(c));
    long n = (long)(stop / step + 0.5);
    for (long k = 0; k < n; k++) {
        fmi3Boolean event = fmi3False, terminate_ = fmi3False, early = fmi3False;
        fmi3Float64 last = 0.0;
        CHECK(do_step(c, k * step, step, fmi3True, &event, &terminate_, &early, &last));
    }
    for (int i = 0; i < nreads; i++) {
        double *v = calloc(reads[i].count, sizeof(double));
        int st = get_f64(c, &reads[i].vr, 1, v, reads[i].count);
        if (st > 1) {
            free(v);
            CHECK(st);
        }
        printf("%u", reads[i].vr);
        for (size_t j = 0; j < reads[i].count; j++) printf(" %.17g", v[j]);
        printf("\n");
        free(v);
    }
    CHECK(terminate(c));
done:
    free_instance(c);
    return failures ? 1 : 0;
}

int main(int argc, char **argv) {
    if (argc < 7) {
        fprintf(stderr, "usage: %s VERSION UNZIPDIR MODEL_IDENTIFIER GUID STOP STEP [--repeat K] [--set VR=VALUE]... "
                        "[VR[:COUNT]]...\n", argv[0]);
        return 2;
    }
    int version = atoi(argv[1]);
    const char *unzip = argv[2], *ident = argv[3], *guid = argv[4];
    double stop = atof(argv[5]), step = atof(argv[6]);
    int repeat = 1, nsets = 0, nreads = 0;
    static Setting sets[MAX_VARS];
    static Reading reads[MAX_VARS];
    for (int i = 7; i < argc; i++) {
        if (strcmp(argv[i], "--repeat") == 0 && i + 1 < argc) {
            repeat = atoi(argv[++i]);
        } else if (strcmp(argv[i], "--set") == 0 && i + 1 < argc && nsets < MAX_VARS) {
            char *eq = strchr(argv[++i], '=');
            if (!eq) return 2;
            sets[nsets].vr = (unsigned)strtoul(argv[i], NULL, 10);
            sets[nsets++].value = atof(eq + 1);
        } else {
            char *colon = strchr(argv[i], ':'), *dash = strchr(argv[i], '-');
            unsigned first = (unsigned)strtoul(argv[i], NULL, 10);
            unsigned last = dash ? (unsigned)strtoul(dash + 1, NULL, 10) : first;
            for (unsigned vr = first; vr <= last && nreads < MAX_VARS; vr++) {
                reads[nreads].vr = vr;
                reads[nreads++].count = colon ? (size_t)strtoul(colon + 1, NULL, 10) : 1;
            }
        }
    }
    char path[4096];
    snprintf(path, sizeof path, "%s/binaries/%s/%s.so", unzip, version == 2 ? "linux64" : "x86_64-linux", ident);
    void *lib = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (!lib) {
        fprintf(stderr, "fmi_host: dlopen failed: %s\n", dlerror());
        return 2;
    }
    int rc = 0;
    for (int r = 0; r < repeat && rc == 0; r++) {
        rc = version == 2 ? run2(lib, unzip, guid, stop, step, sets, nsets, reads, nreads)
                          : run3(lib, unzip, guid, stop, step, sets, nsets, reads, nreads);
    }
    if (dlclose(lib) != 0) {
        fprintf(stderr, "fmi_host: dlclose failed: %s\n", dlerror());
        return 2;
    }
    fflush(stdout);
    return rc;
}
