/*
 * A minimal FMI 2.0 co-simulation host in C, the way FMI Library or a Modelica tool
 * loads an FMU: dlopen(binaries/linux64/<id>.so, RTLD_NOW | RTLD_LOCAL), no Python in
 * the process.  tests/test_hosts.py compiles it with gcc and runs the closed loop.
 *
 * usage: closed_loop_host STEPS H A_DIR A_ID A_GUID {B_DIR B_ID B_GUID | -} [ITEM ...]
 *   A_DIR, B_DIR: extracted FMUs; A_ID, B_ID: model identifiers; *_GUID: their guids;
 *   "-" instead of B's three: one FMU only (dist/ClosedLoop.fmu, the loop inside).
 *   ITEM: set:{a|b}:{r|i}:VR:VALUE   start value, before initialisation
 *         link:{a|b}:VR:{a|b}:VR     each step, output -> input (Jacobi: all outputs
 *                                    are read at t_k before any input is set)
 *         out:{a|b}:{r|i}:VR         printed in every row
 *         log                        instantiate with loggingOn
 *         python:LIB                 dlopen LIB (a libpython) RTLD_LOCAL before the FMUs
 *         python-start               and start it (Py_InitializeEx(0), GIL released):
 *                                    a Python host whose Python is not global
 * Prints one row per time t_0 .. t_STEPS: t and the out values, each with %.17g.
 * Exit status: 0 done; 3 an instantiation returned NULL; 4 a call returned neither
 * fmi2OK nor fmi2Warning (the status and the time go to stderr); 2 usage.
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

typedef struct {
    void *lib;
    fmi2Component c;
    fmi2InstantiateTYPE *instantiate;
    fmi2FreeInstanceTYPE *free_instance;
    fmi2SetupExperimentTYPE *setup;
    fmi2EnterInitializationModeTYPE *enter_init;
    fmi2ExitInitializationModeTYPE *exit_init;
    fmi2GetRealTYPE *get_real;
    fmi2SetRealTYPE *set_real;
    fmi2GetIntegerTYPE *get_integer;
    fmi2SetIntegerTYPE *set_integer;
    fmi2DoStepTYPE *do_step;
    fmi2TerminateTYPE *terminate;
} Fmu;

static void logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status,
                   fmi2String category, fmi2String message, ...)
{
    (void)env;
    va_list ap;
    va_start(ap, message);
    fprintf(stderr, "[%s %d %s] ", name ? name : "?", (int)status, category ? category : "");
    vfprintf(stderr, message, ap);
    fputc('\n', stderr);
    va_end(ap);
}

static void *need(void *lib, const char *name)
{
    void *f = dlsym(lib, name);
    if (!f) {
        fprintf(stderr, "missing %s: %s\n", name, dlerror());
        exit(2);
    }
    return f;
}

static void check(fmi2Status s, const char *what, double t)
{
    if (s != fmi2OK && s != fmi2Warning) {
        fprintf(stderr, "%s returned status %d at t = %.17g\n", what, (int)s, t);
        exit(4);
    }
}

static void load(Fmu *f, const char *dir, const char *id)
{
    char path[4096];
    snprintf(path, sizeof path, "%s/binaries/linux64/%s.so", dir, id);
    f->lib = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (!f->lib) {
        fprintf(stderr, "dlopen %s: %s\n", path, dlerror());
        exit(2);
    }
    /* asked before any instantiation, as FMI Library does: no Python needed for them */
    fmi2GetVersionTYPE *version = need(f->lib, "fmi2GetVersion");
    fmi2GetTypesPlatformTYPE *platform = need(f->lib, "fmi2GetTypesPlatform");
    if (strcmp(version(), fmi2Version) != 0 || strcmp(platform(), fmi2TypesPlatform) != 0) {
        fprintf(stderr, "%s: fmi2GetVersion %s, fmi2GetTypesPlatform %s\n", path, version(), platform());
        exit(2);
    }
    f->instantiate = need(f->lib, "fmi2Instantiate");
    f->free_instance = need(f->lib, "fmi2FreeInstance");
    f->setup = need(f->lib, "fmi2SetupExperiment");
    f->enter_init = need(f->lib, "fmi2EnterInitializationMode");
    f->exit_init = need(f->lib, "fmi2ExitInitializationMode");
    f->get_real = need(f->lib, "fmi2GetReal");
    f->set_real = need(f->lib, "fmi2SetReal");
    f->get_integer = need(f->lib, "fmi2GetInteger");
    f->set_integer = need(f->lib, "fmi2SetInteger");
    f->do_step = need(f->lib, "fmi2DoStep");
    f->terminate = need(f->lib, "fmi2Terminate");
}

static const fmi2CallbackFunctions callbacks = {logger, calloc, free, NULL, NULL};

static void instantiate(Fmu *f, const char *dir, const char *id, const char *guid, int log_on)
{
    char uri[4200];
    snprintf(uri, sizeof uri, "file://%s/resources", dir);
    f->c = f->instantiate(id, fmi2CoSimulation, guid, uri, &callbacks, fmi2False, log_on);
    if (!f->c) {
        fprintf(stderr, "fmi2Instantiate(%s) returned NULL\n", id);
        f->free_instance(NULL); /* what ecos does next: it must not crash */
        exit(3);
    }
}

#define MAX_ITEMS 64
typedef struct { int fmu; char type; fmi2ValueReference vr; double value; } Item;
typedef struct { int from; fmi2ValueReference out; int to; fmi2ValueReference in; } Link;

int main(int argc, char **argv)
{
    int n_fmus = (argc > 6 && strcmp(argv[6], "-") == 0) ? 1 : 2, first_item = n_fmus == 1 ? 7 : 9;
    if (argc < first_item) {
        fprintf(stderr, "usage: %s STEPS H A_DIR A_ID A_GUID {B_DIR B_ID B_GUID | -} [ITEM ...]\n", argv[0]);
        return 2;
    }
    long steps = strtol(argv[1], NULL, 10);
    double h = strtod(argv[2], NULL);
    Fmu fmu[2];
    const char *dirs[2] = {argv[3], argv[6]}, *ids[2] = {argv[4], argv[7]}, *guids[2] = {argv[5], argv[8]};
    Item sets[MAX_ITEMS], outs[MAX_ITEMS];
    Link links[MAX_ITEMS];
    int n_sets = 0, n_outs = 0, n_links = 0, log_on = 0, python_start = 0;
    const char *python_lib = NULL;
    for (int i = first_item; i < argc; ++i) {
        char a = 0, b = 0, t = 0;
        unsigned vr = 0, vr2 = 0;
        double v = 0;
        if (sscanf(argv[i], "set:%c:%c:%u:%lf", &a, &t, &vr, &v) == 4 && n_sets < MAX_ITEMS)
            sets[n_sets++] = (Item){a == 'b', t, vr, v};
        else if (sscanf(argv[i], "link:%c:%u:%c:%u", &a, &vr, &b, &vr2) == 4 && n_links < MAX_ITEMS)
            links[n_links++] = (Link){a == 'b', vr, b == 'b', vr2};
        else if (sscanf(argv[i], "out:%c:%c:%u", &a, &t, &vr) == 3 && n_outs < MAX_ITEMS)
            outs[n_outs++] = (Item){a == 'b', t, vr, 0};
        else if (strcmp(argv[i], "log") == 0)
            log_on = 1;
        else if (strncmp(argv[i], "python:", 7) == 0)
            python_lib = argv[i] + 7;
        else if (strcmp(argv[i], "python-start") == 0)
            python_start = 1;
        else {
            fprintf(stderr, "bad item %s\n", argv[i]);
            return 2;
        }
    }
    int names_b = 0;
    for (int i = 0; i < n_sets; ++i) names_b |= sets[i].fmu;
    for (int i = 0; i < n_outs; ++i) names_b |= outs[i].fmu;
    for (int i = 0; i < n_links; ++i) names_b |= links[i].from | links[i].to;
    if (n_fmus == 1 && names_b) {
        fprintf(stderr, "an item names FMU b, but there is one FMU\n");
        return 2;
    }
    if (python_lib) {
        void *py = dlopen(python_lib, RTLD_NOW | RTLD_LOCAL);
        if (!py) {
            fprintf(stderr, "dlopen %s: %s\n", python_lib, dlerror());
            return 2;
        }
        if (python_start) {
            void (*initialize)(int) = (void (*)(int))need(py, "Py_InitializeEx");
            void *(*save_thread)(void) = (void *(*)(void))need(py, "PyEval_SaveThread");
            initialize(0);
            save_thread();
        }
    }
    for (int k = 0; k < n_fmus; ++k) load(&fmu[k], dirs[k], ids[k]);
    for (int k = 0; k < n_fmus; ++k) {
        instantiate(&fmu[k], dirs[k], ids[k], guids[k], log_on);
        check(fmu[k].setup(fmu[k].c, fmi2False, 0.0, 0.0, fmi2False, 0.0), "fmi2SetupExperiment", 0.0);
    }
    for (int i = 0; i < n_sets; ++i) {
        Fmu *f = &fmu[sets[i].fmu];
        if (sets[i].type == 'i') {
            fmi2Integer v = (fmi2Integer)sets[i].value;
            check(f->set_integer(f->c, &sets[i].vr, 1, &v), "fmi2SetInteger", 0.0);
        } else {
            check(f->set_real(f->c, &sets[i].vr, 1, &sets[i].value), "fmi2SetReal", 0.0);
        }
    }
    for (int k = 0; k < n_fmus; ++k) {
        check(fmu[k].enter_init(fmu[k].c), "fmi2EnterInitializationMode", 0.0);
        check(fmu[k].exit_init(fmu[k].c), "fmi2ExitInitializationMode", 0.0);
    }
    double values[MAX_ITEMS];
    for (long step = 0;; ++step) {
        double t = step * h; /* as the test's fmpy loop computes it */
        printf("%.17g", t);
        for (int i = 0; i < n_outs; ++i) {
            Fmu *f = &fmu[outs[i].fmu];
            double v;
            if (outs[i].type == 'i') {
                fmi2Integer iv;
                check(f->get_integer(f->c, &outs[i].vr, 1, &iv), "fmi2GetInteger", t);
                v = iv;
            } else {
                check(f->get_real(f->c, &outs[i].vr, 1, &v), "fmi2GetReal", t);
            }
            printf(" %.17g", v);
        }
        printf("\n");
        if (step == steps) break;
        for (int i = 0; i < n_links; ++i) {
            Fmu *f = &fmu[links[i].from];
            check(f->get_real(f->c, &links[i].out, 1, &values[i]), "fmi2GetReal", t);
        }
        for (int i = 0; i < n_links; ++i) {
            Fmu *f = &fmu[links[i].to];
            check(f->set_real(f->c, &links[i].in, 1, &values[i]), "fmi2SetReal", t);
        }
        for (int k = 0; k < n_fmus; ++k) check(fmu[k].do_step(fmu[k].c, t, h, fmi2True), "fmi2DoStep", t);
    }
    for (int k = 0; k < n_fmus; ++k) {
        check(fmu[k].terminate(fmu[k].c), "fmi2Terminate", steps * h);
        fmu[k].free_instance(fmu[k].c);
    }
    return 0;
}
