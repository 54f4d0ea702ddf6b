/*
 * The binary of a PythonFMU FMU for Linux hosts that are not Python (issue 8).
 *
 * Built by `flexdrive build` as binaries/linux64/<modelIdentifier>.so; PythonFMU's own
 * binary ships unchanged beside it as binaries/linux64/libpythonfmu-export.so.
 * PythonFMU's binary leaves every Py_* symbol to the host process, so a host that is
 * not Python (a C program, FMI Library, ecos, a Modelica tool) cannot load it.  This
 * library can: on the first fmi2Instantiate it
 *
 *   1. looks for the Python C API in the process (dlsym(RTLD_DEFAULT, "Py_IsInitialized"),
 *      else a loaded libpython3*.so, made global); in a Python host (fmpy, libcosimpy) it
 *      is there and initialised: go to 5;
 *   2. picks an interpreter: $FLEXDRIVE_PYTHON if set (and then only that one), else the
 *      python named in resources/flexdrive_python.txt if the build recorded the one that
 *      built the FMU (a user's build; the committed dist/ names none), then `python3` on
 *      PATH;
 *   3. asks it once, in a child process, for its version, sys.executable and shared
 *      libpython, and whether it imports the modules the FMU's Python code needs
 *      (listed in the same resources file: numpy, scipy...); the first that passes wins;
 *   4. dlopens that libpython RTLD_NOW | RTLD_GLOBAL (Python's own extension modules
 *      need its symbols in the global scope even when the host opened this FMU with
 *      RTLD_LOCAL), sets the program name to that sys.executable (so the embedded
 *      interpreter takes that python's or venv's prefix and site-packages instead of
 *      guessing from PATH), and initialises Python without signal handlers;
 *   5. dlopens PythonFMU's binary RTLD_LOCAL and forwards every FMI 2.0 co-simulation
 *      function to it, with one change: PythonFMU's messages with a status other than
 *      fmi2OK reach the host even while its logging is off (see Instance below).
 *
 * When no interpreter passes, fmi2Instantiate logs (through the host's logger and on
 * stderr) what each candidate lacked and how to name another, and returns NULL; every
 * other function is safe to call then (fmi2FreeInstance(NULL) does nothing).
 *
 * Python is never finalised: it cannot be initialised twice in one process with numpy
 * loaded, and a host may free and instantiate again.
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <errno.h>
#include <fcntl.h>
#include <limits.h>
#include <link.h>
#include <pthread.h>
#include <spawn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/wait.h>
#include <unistd.h>
#include <wchar.h>

#include "fmi2Functions.h"

#define PYTHONFMU_LIBRARY "libpythonfmu-export.so"
#define CONFIG_FILE "flexdrive_python.txt"
#define PYTHON_VARIABLE "FLEXDRIVE_PYTHON"
#define MAX_TEXT 8192

extern char **environ;

/* ------------------------------------------------------------------ forwarding table */
#define FORWARDED(X)                                                                     \
    X(fmi2SetDebugLogging) X(fmi2Instantiate) X(fmi2FreeInstance) X(fmi2SetupExperiment) \
    X(fmi2EnterInitializationMode) X(fmi2ExitInitializationMode) X(fmi2Terminate)        \
    X(fmi2Reset) X(fmi2GetReal) X(fmi2GetInteger) X(fmi2GetBoolean) X(fmi2GetString)     \
    X(fmi2SetReal) X(fmi2SetInteger) X(fmi2SetBoolean) X(fmi2SetString)                  \
    X(fmi2GetFMUstate) X(fmi2SetFMUstate) X(fmi2FreeFMUstate)                            \
    X(fmi2SerializedFMUstateSize) X(fmi2SerializeFMUstate) X(fmi2DeSerializeFMUstate)    \
    X(fmi2GetDirectionalDerivative) X(fmi2SetRealInputDerivatives)                       \
    X(fmi2GetRealOutputDerivatives) X(fmi2DoStep) X(fmi2CancelStep) X(fmi2GetStatus)     \
    X(fmi2GetRealStatus) X(fmi2GetIntegerStatus) X(fmi2GetBooleanStatus)                 \
    X(fmi2GetStringStatus)

#define MEMBER(name) name##TYPE *name;
static struct { FORWARDED(MEMBER) } target;

/* The outcome of the first fmi2Instantiate, kept for the life of the process. */
enum { UNTRIED = 0, READY = 1, FAILED = -1 };
static pthread_mutex_t prepare_lock = PTHREAD_MUTEX_INITIALIZER;
static int state = UNTRIED;
static char failure[MAX_TEXT];  /* why it failed: what is missing and how to fix it */
static char chosen[MAX_TEXT];   /* which python was chosen (logged when logging is on) */

/* ------------------------------------------------------------------ small helpers */
static void append(char *buf, const char *fmt, ...) __attribute__((format(printf, 2, 3)));
static void append(char *buf, const char *fmt, ...)
{
    size_t used = strlen(buf);
    if (used + 1 >= MAX_TEXT) return;
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(buf + used, MAX_TEXT - used, fmt, ap);
    va_end(ap);
}

/* The FMI logger's message is a printf format: text with a '%' goes as an argument
 * (hosts that print the message as it is then still print text without one right). */
static void to_host(const fmi2CallbackFunctions *cb, fmi2String name, fmi2Status status,
                    fmi2String category, const char *text)
{
    if (!cb || !cb->logger || !text) return;
    if (strchr(text, '%'))
        cb->logger(cb->componentEnvironment, name, status, category, "%s", text);
    else
        cb->logger(cb->componentEnvironment, name, status, category, text);
}

static void chomp(char *s)
{
    size_t n = strlen(s);
    while (n > 0 && (s[n - 1] == '\n' || s[n - 1] == '\r' || s[n - 1] == ' ')) s[--n] = '\0';
}

/* This library's directory (where PythonFMU's binary sits beside it). */
static int own_directory(char *out, size_t size)
{
    Dl_info info;
    if (!dladdr((void *)&own_directory, &info) || !info.dli_fname) return 0;
    snprintf(out, size, "%s", info.dli_fname);
    char *slash = strrchr(out, '/');
    if (!slash) return 0;
    *slash = '\0';
    return 1;
}

/* fmuResourceLocation ("file:///x/resources", "file:/x", "file://localhost/x", %-escaped)
 * as a path; without one, the resources/ folder two levels above this binary. */
static void resources_directory(const char *uri, char *out, size_t size)
{
    out[0] = '\0';
    if (uri && strncmp(uri, "file:", 5) == 0) {
        const char *p = uri + 5;
        if (strncmp(p, "//localhost/", 12) == 0) p += 11;
        else if (strncmp(p, "///", 3) == 0) p += 2;
        size_t n = 0;
        for (; *p && n + 1 < size; ++p) {
            if (p[0] == '%' && p[1] && p[2]) {
                char hex[3] = {p[1], p[2], '\0'};
                out[n++] = (char)strtol(hex, NULL, 16);
                p += 2;
            } else {
                out[n++] = *p;
            }
        }
        out[n] = '\0';
        while (n > 1 && out[n - 1] == '/') out[--n] = '\0';
        return;
    }
    char dir[PATH_MAX];
    if (own_directory(dir, sizeof dir)) snprintf(out, size, "%s/../../resources", dir);
}

/* ------------------------------------------------------------------ the build's file */
struct config {
    char python[PATH_MAX];  /* the python that built the FMU ("" if none) */
    char modules[1024];     /* space-separated modules its Python code imports */
    int min_major, min_minor;
};

static void read_config(const char *resources, struct config *cfg)
{
    memset(cfg, 0, sizeof *cfg);
    snprintf(cfg->modules, sizeof cfg->modules, "numpy scipy");
    cfg->min_major = 3;
    cfg->min_minor = 11;
    char path[PATH_MAX + 64];
    snprintf(path, sizeof path, "%s/%s", resources, CONFIG_FILE);
    FILE *f = fopen(path, "r");
    if (!f) return;
    char line[2048];
    while (fgets(line, sizeof line, f)) {
        chomp(line);
        if (strncmp(line, "python ", 7) == 0) snprintf(cfg->python, sizeof cfg->python, "%s", line + 7);
        else if (strncmp(line, "modules ", 8) == 0) snprintf(cfg->modules, sizeof cfg->modules, "%s", line + 8);
        else if (strncmp(line, "min_python ", 11) == 0)
            sscanf(line + 11, "%d.%d", &cfg->min_major, &cfg->min_minor);
    }
    fclose(f);
}

/* ------------------------------------------------------------------ asking a python */
/* Run by the candidate interpreter: one "key=value" line each (argv: the modules).
 * Packages are imported (a numpy built for another Python fails there), submodules only
 * found: importing scipy.stats and the like would double the host's start-up time. */
static const char QUERY[] =
    "import importlib, importlib.util, os, sys, sysconfig\n"
    "if sys.path and sys.path[0] in ('', os.getcwd()):\n"
    "    del sys.path[0]\n"
    "print('executable=' + (sys.executable or ''))\n"
    "print('version=%d.%d.%d' % sys.version_info[:3])\n"
    "libdir = sysconfig.get_config_var('LIBDIR') or ''\n"
    "dirs = [libdir, os.path.join(libdir, sysconfig.get_config_var('MULTIARCH') or '')]\n"
    "names = [sysconfig.get_config_var(k) or '' for k in ('INSTSONAME', 'LDLIBRARY')]\n"
    "found = [os.path.join(d, n) for n in names if '.so' in n for d in dirs\n"
    "         if os.path.exists(os.path.join(d, n))]\n"
    "print('libpython=' + (found[0] if found else ''))\n"
    "missing = []\n"
    "for m in sys.argv[1:]:\n"
    "    try:\n"
    "        importlib.import_module(m.split('.')[0])\n"
    "        if '.' in m and importlib.util.find_spec(m) is None:\n"
    "            raise ModuleNotFoundError('No module named %r' % m)\n"
    "    except Exception as e:\n"
    "        missing.append('%s (%s: %s)' % (m, type(e).__name__, str(e).splitlines()[0] if str(e) else ''))\n"
    "print('missing=' + '; '.join(missing))\n"
    "print('done=1')\n";

struct answer {
    char executable[PATH_MAX];
    char libpython[PATH_MAX];
    char missing[2048];
    int major, minor, patch;
    int done;
};

/* Run `python -c QUERY modules...`; 1 if it answered (whatever it said), else 0 with
 * `why` set.  stdout and stderr go to one pipe; lines that are not answers are kept as
 * the python's complaint. */
static int ask(const char *python, const char *modules, struct answer *ans, char *why, size_t why_size)
{
    memset(ans, 0, sizeof *ans);
    char mods[1024];
    snprintf(mods, sizeof mods, "%s", modules);
    char *argv[64];
    int argc = 0;
    argv[argc++] = (char *)python;
    argv[argc++] = "-c";
    argv[argc++] = (char *)QUERY;
    for (char *save = NULL, *tok = strtok_r(mods, " ", &save); tok && argc < 62;
         tok = strtok_r(NULL, " ", &save))
        argv[argc++] = tok;
    argv[argc] = NULL;

    int fds[2];
    if (pipe2(fds, O_CLOEXEC) != 0) {
        snprintf(why, why_size, "cannot create a pipe (%s)", strerror(errno));
        return 0;
    }
    posix_spawn_file_actions_t actions;
    posix_spawn_file_actions_init(&actions);
    posix_spawn_file_actions_addopen(&actions, 0, "/dev/null", O_RDONLY, 0);
    posix_spawn_file_actions_adddup2(&actions, fds[1], 1);
    posix_spawn_file_actions_adddup2(&actions, fds[1], 2);
    pid_t pid;
    int rc = posix_spawnp(&pid, python, &actions, NULL, argv, environ);
    posix_spawn_file_actions_destroy(&actions);
    close(fds[1]);
    if (rc != 0) {
        close(fds[0]);
        snprintf(why, why_size, "cannot be run (%s)", strerror(rc));
        return 0;
    }
    FILE *out = fdopen(fds[0], "r");
    char line[4096], other[512] = "";
    while (out && fgets(line, sizeof line, out)) {
        chomp(line);
        if (strncmp(line, "executable=", 11) == 0) snprintf(ans->executable, sizeof ans->executable, "%s", line + 11);
        else if (strncmp(line, "libpython=", 10) == 0) snprintf(ans->libpython, sizeof ans->libpython, "%s", line + 10);
        else if (strncmp(line, "missing=", 8) == 0) snprintf(ans->missing, sizeof ans->missing, "%s", line + 8);
        else if (strncmp(line, "version=", 8) == 0) sscanf(line + 8, "%d.%d.%d", &ans->major, &ans->minor, &ans->patch);
        else if (strcmp(line, "done=1") == 0) ans->done = 1;
        else if (line[0] && strlen(other) + strlen(line) + 3 < sizeof other) {
            if (other[0]) strcat(other, " | ");
            strcat(other, line);
        }
    }
    if (out) fclose(out); else close(fds[0]);
    int status = 0;
    /* ECHILD (a host that reaps its children itself) leaves status 0: the answer decides */
    while (waitpid(pid, &status, 0) < 0 && errno == EINTR) {}
    if (!ans->done || (WIFEXITED(status) && WEXITSTATUS(status) != 0) || WIFSIGNALED(status)) {
        if (WIFEXITED(status) && WEXITSTATUS(status) == 127 && !other[0])
            snprintf(why, why_size, "not found");
        else
            snprintf(why, why_size, "did not answer (exit status %d%s%s)",
                     WIFEXITED(status) ? WEXITSTATUS(status) : -1, other[0] ? ": " : "", other);
        return 0;
    }
    return 1;
}

/* 1 if `python` can host the FMU (`ans` filled), else 0 with the reason in `why`. */
static int usable(const char *python, const struct config *cfg, struct answer *ans, char *why, size_t why_size)
{
    if (!ask(python, cfg->modules, ans, why, why_size)) return 0;
    /* name the interpreter itself where the candidate is another name for it */
    char self[PATH_MAX + 4] = "";
    if (ans->executable[0] && strcmp(ans->executable, python) != 0)
        snprintf(self, sizeof self, "(%s) ", ans->executable);
    if (ans->major < cfg->min_major || (ans->major == cfg->min_major && ans->minor < cfg->min_minor)) {
        snprintf(why, why_size, "%sis Python %d.%d.%d; the FMU needs Python %d.%d or newer", self,
                 ans->major, ans->minor, ans->patch, cfg->min_major, cfg->min_minor);
        return 0;
    }
    if (ans->missing[0]) {
        snprintf(why, why_size, "%slacks %s: install them there (%s -m pip install numpy scipy)",
                 self, ans->missing, ans->executable[0] ? ans->executable : python);
        return 0;
    }
    if (!ans->libpython[0]) {
        snprintf(why, why_size, "%shas no shared libpython (it was built without --enable-shared, "
                 "or its libpython%d.%d.so is not installed): use one that has it (Debian/Ubuntu: "
                 "apt-get install libpython%d.%d; pyenv: PYTHON_CONFIGURE_OPTS=--enable-shared)",
                 self, ans->major, ans->minor, ans->major, ans->minor);
        return 0;
    }
    if (!ans->executable[0]) {
        snprintf(why, why_size, "does not report its sys.executable");
        return 0;
    }
    return 1;
}

/* ------------------------------------------------------------------ starting Python */
typedef int IsInitializedFn(void);
typedef void SetProgramNameFn(const wchar_t *);
typedef wchar_t *DecodeLocaleFn(const char *, size_t *);
typedef void InitializeExFn(int);
typedef void *SaveThreadFn(void);
/* Python 3.14's layout-independent configuration (PEP 741) */
typedef void *InitConfigCreateFn(void);
typedef int InitConfigSetStrFn(void *, const char *, const char *);
typedef int InitConfigSetIntFn(void *, const char *, long long);
typedef int InitializeFromInitConfigFn(void *);
typedef int InitConfigGetErrorFn(void *, const char **);
typedef void InitConfigFreeFn(void *);

static int start_python(const struct answer *ans)
{
    void *lib = dlopen(ans->libpython, RTLD_NOW | RTLD_GLOBAL);
    if (!lib) {
        append(failure, "  cannot load %s: %s\n", ans->libpython, dlerror());
        return 0;
    }
    IsInitializedFn *is_initialized = (IsInitializedFn *)dlsym(lib, "Py_IsInitialized");
    SaveThreadFn *save_thread = (SaveThreadFn *)dlsym(lib, "PyEval_SaveThread");
    if (!is_initialized || !save_thread) {
        append(failure, "  %s is not a libpython (no Py_IsInitialized)\n", ans->libpython);
        return 0;
    }
    if (is_initialized()) return 1;

    InitConfigCreateFn *create = (InitConfigCreateFn *)dlsym(lib, "PyInitConfig_Create");
    if (create) {
        InitConfigSetStrFn *set_str = (InitConfigSetStrFn *)dlsym(lib, "PyInitConfig_SetStr");
        InitConfigSetIntFn *set_int = (InitConfigSetIntFn *)dlsym(lib, "PyInitConfig_SetInt");
        InitializeFromInitConfigFn *init = (InitializeFromInitConfigFn *)dlsym(lib, "Py_InitializeFromInitConfig");
        InitConfigGetErrorFn *get_error = (InitConfigGetErrorFn *)dlsym(lib, "PyInitConfig_GetError");
        InitConfigFreeFn *free_config = (InitConfigFreeFn *)dlsym(lib, "PyInitConfig_Free");
        void *config = create();
        if (!config || !set_str || !set_int || !init || !get_error || !free_config) {
            append(failure, "  %s: incomplete PyInitConfig API\n", ans->libpython);
            return 0;
        }
        const char *err = NULL;
        if (set_str(config, "program_name", ans->executable) < 0 ||
            set_int(config, "install_signal_handlers", 0) < 0 || init(config) < 0) {
            get_error(config, &err);
            append(failure, "  Python (%s) did not start: %s\n", ans->executable, err ? err : "?");
            free_config(config);
            return 0;
        }
        free_config(config);
    } else {
        SetProgramNameFn *set_program_name = (SetProgramNameFn *)dlsym(lib, "Py_SetProgramName");
        DecodeLocaleFn *decode = (DecodeLocaleFn *)dlsym(lib, "Py_DecodeLocale");
        InitializeExFn *initialize = (InitializeExFn *)dlsym(lib, "Py_InitializeEx");
        if (!set_program_name || !decode || !initialize) {
            append(failure, "  %s lacks Py_SetProgramName/Py_DecodeLocale/Py_InitializeEx\n", ans->libpython);
            return 0;
        }
        /* kept for the process's life: Python keeps the pointer */
        wchar_t *program = decode(ans->executable, NULL);
        if (!program) {
            append(failure, "  cannot decode the path %s\n", ans->executable);
            return 0;
        }
        set_program_name(program);
        initialize(0); /* 0: leave the host's signal handlers alone */
    }
    /* Release the GIL: PythonFMU takes it per call (PyGILState_Ensure), from any thread. */
    save_thread();
    return 1;
}

/* dl_iterate_phdr callback: the first loaded libpython3*.so* (its path into `data`). */
static int find_libpython(struct dl_phdr_info *info, size_t size, void *data)
{
    (void)size;
    const char *name = info->dlpi_name;
    const char *base = name ? strrchr(name, '/') : NULL;
    base = base ? base + 1 : name;
    if (base && strncmp(base, "libpython3", 10) == 0 && strstr(base, ".so")) {
        snprintf((char *)data, PATH_MAX, "%s", name);
        return 1;
    }
    return 0;
}

/* Py_IsInitialized of a Python already in the process, or NULL; `where` gets the file
 * that holds it.  A Python host exports the C API globally (its executable or its
 * libpython); a libpython some host loaded RTLD_LOCAL is promoted to the global scope
 * (PythonFMU's binary and Python's extension modules look the API up there), so that a
 * second libpython is never loaded beside it. */
static IsInitializedFn *python_in_process(char *where, size_t size)
{
    where[0] = '\0';
    void *f = dlsym(RTLD_DEFAULT, "Py_IsInitialized");
    if (!f) {
        char path[PATH_MAX] = "";
        dl_iterate_phdr(find_libpython, path);
        void *lib = path[0] ? dlopen(path, RTLD_NOW | RTLD_NOLOAD | RTLD_GLOBAL) : NULL;
        f = lib ? dlsym(lib, "Py_IsInitialized") : NULL;
    }
    Dl_info info;
    if (f && dladdr(f, &info) && info.dli_fname) snprintf(where, size, "%s", info.dli_fname);
    return (IsInitializedFn *)f;
}

static int same_file(const char *a, const char *b)
{
    char ra[PATH_MAX], rb[PATH_MAX];
    return realpath(a, ra) && realpath(b, rb) && strcmp(ra, rb) == 0;
}

/* PythonFMU 0.7's binary keeps its interpreter guard in a static std::shared_ptr
 * (pyState) and also empties it from a library destructor (onLibraryUnload calls
 * finalizePythonInterpreter, which assigns nullptr).  At exit() the C++ static
 * destructor runs first (an exit handler registered when that library was loaded), and
 * then _dl_fini runs the library destructor, which assigns to the destroyed shared_ptr
 * and releases its freed control block a second time: a use after free that glibc now
 * and then catches as "corrupted double-linked list" (SIGABRT), after all the host's
 * work (valgrind: "Invalid read of size 4 at finalizePythonInterpreter ... inside a
 * block free'd" by __run_exit_handlers).  Exit handlers run in the reverse order of
 * their registration, so one registered after that library is loaded runs before its
 * static destructor: it empties pyState while the shared_ptr is alive, and both later
 * releases find nothing to release.  (atexit in a shared library runs at its dlclose
 * if that comes first: pyState is emptied then, harmless, as a new instance makes a
 * new one.)  PythonFMU's guard never owns the interpreter here: Python is running
 * before PythonFMU's first instance, so releasing it finalises nothing. */
typedef void ReleaseFn(void);
static ReleaseFn *release_at_exit;

static void release_python_state(void)
{
    if (release_at_exit) release_at_exit();
}

/* Find and start a Python unless the host has one; then open PythonFMU's binary.
 * Called once, under prepare_lock.  Sets `state`, and `failure` when it fails. */
static void prepare(const char *resource_uri)
{
    failure[0] = '\0';
    chosen[0] = '\0';
    char loaded[PATH_MAX];
    IsInitializedFn *in_process = python_in_process(loaded, sizeof loaded);
    if (in_process && in_process()) {
        snprintf(chosen, sizeof chosen, "the host's own Python interpreter");
    } else {
        char resources[PATH_MAX];
        resources_directory(resource_uri, resources, sizeof resources);
        struct config cfg;
        read_config(resources, &cfg);
        const char *candidates[3];
        const char *origins[3];
        int n = 0;
        const char *named = getenv(PYTHON_VARIABLE);
        if (named && named[0]) {
            candidates[n] = named;
            origins[n++] = "$" PYTHON_VARIABLE;
        } else {
            if (cfg.python[0]) {
                candidates[n] = cfg.python;
                origins[n++] = "resources/" CONFIG_FILE " (the python that built the FMU)";
            }
            candidates[n] = "python3";
            origins[n++] = "PATH";
        }
        struct answer ans;
        char why[4096];
        int found = 0;
        for (int i = 0; i < n && !found; ++i) {
            if (usable(candidates[i], &cfg, &ans, why, sizeof why)) {
                found = 1;
                snprintf(chosen, sizeof chosen, "%s (from %s, Python %d.%d.%d, %s)", ans.executable,
                         origins[i], ans.major, ans.minor, ans.patch, ans.libpython);
            } else {
                append(failure, "  %s from %s: %s\n", candidates[i], origins[i], why);
            }
        }
        if (!found) {
            char head[MAX_TEXT];
            snprintf(head, sizeof head,
                     "no usable Python interpreter for this FMU (it runs Python code: it needs "
                     "Python %d.%d or newer, built with --enable-shared, with %s importable).\n"
                     "Tried:\n%s"
                     "Fix: set %s to a python that has them (e.g. export %s=/path/to/venv/bin/python), "
                     "or put such a python3 first on PATH.",
                     cfg.min_major, cfg.min_minor, cfg.modules, failure, PYTHON_VARIABLE,
                     PYTHON_VARIABLE);
            snprintf(failure, sizeof failure, "%s", head);
            state = FAILED;
            return;
        }
        if (in_process && !same_file(loaded, ans.libpython)) {
            /* a libpython nobody started is in the process: a second one would clash */
            snprintf(failure, sizeof failure,
                     "the process already holds a Python library that is not started (%s), and "
                     "the interpreter found, %s, has another one.\nFix: set %s to the python of %s.",
                     loaded, chosen, PYTHON_VARIABLE, loaded);
            state = FAILED;
            return;
        }
        if (!start_python(&ans)) {
            char head[MAX_TEXT];
            snprintf(head, sizeof head, "could not start the Python interpreter %s:\n%s"
                     "Fix: set %s to another python.", chosen, failure, PYTHON_VARIABLE);
            snprintf(failure, sizeof failure, "%s", head);
            state = FAILED;
            return;
        }
    }
    char path[PATH_MAX + 64], dir[PATH_MAX];
    if (!own_directory(dir, sizeof dir)) {
        snprintf(failure, sizeof failure, "cannot locate this FMU's binary directory (dladdr failed)");
        state = FAILED;
        return;
    }
    snprintf(path, sizeof path, "%s/%s", dir, PYTHONFMU_LIBRARY);
    void *lib = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (!lib) {
        snprintf(failure, sizeof failure, "cannot load PythonFMU's binary %s: %s", path, dlerror());
        state = FAILED;
        return;
    }
#define RESOLVE(name)                                                                 \
    target.name = (name##TYPE *)dlsym(lib, #name);                                    \
    if (!target.name) {                                                               \
        snprintf(failure, sizeof failure, "%s does not export %s", path, #name);      \
        memset(&target, 0, sizeof target);                                            \
        state = FAILED;                                                               \
        return;                                                                       \
    }
    FORWARDED(RESOLVE)
#undef RESOLVE
    release_at_exit = (ReleaseFn *)dlsym(lib, "finalizePythonInterpreter");
    if (release_at_exit) atexit(release_python_state);
    state = READY;
}

static void report(const fmi2CallbackFunctions *functions, fmi2String instance_name,
                   fmi2Status status, const char *category, const char *message)
{
    if (status != fmi2OK) fprintf(stderr, "FMU %s: %s\n", instance_name ? instance_name : "?", message);
    to_host(functions, instance_name, status, category, message);
}

/* ------------------------------------------------------------------ instances */
/* What the host gets as its fmi2Component.  PythonFMU passes its log messages to the
 * host only while its debug logging is on, errors too (an exception in do_step would
 * end a run with fmi2Fatal and no word why): PythonFMU's logging is kept on, and this
 * filter passes every message whose status is not fmi2OK, and the fmi2OK ones only
 * while the host has logging on. */
typedef struct {
    fmi2Component inner;              /* PythonFMU's instance */
    fmi2CallbackFunctions callbacks;  /* given to PythonFMU: the host's, with filter_logger */
    const fmi2CallbackFunctions *host;
    volatile int debug;               /* the host's loggingOn / fmi2SetDebugLogging */
} Instance;

static void filter_logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status,
                          fmi2String category, fmi2String message, ...)
{
    const Instance *inst = env;
    if (!inst || (status == fmi2OK && !inst->debug)) return;
    to_host(inst->host, name, status, category, message); /* PythonFMU hands over plain text */
}

/* ------------------------------------------------------------------ the FMI functions */
FMI2_Export const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }

FMI2_Export const char *fmi2GetVersion(void) { return fmi2Version; }

FMI2_Export fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType,
                                          fmi2String fmuGUID, fmi2String fmuResourceLocation,
                                          const fmi2CallbackFunctions *functions,
                                          fmi2Boolean visible, fmi2Boolean loggingOn)
{
    pthread_mutex_lock(&prepare_lock);
    int first = state == UNTRIED;
    if (first) prepare(fmuResourceLocation);
    pthread_mutex_unlock(&prepare_lock);
    if (state != READY) {
        report(functions, instanceName, fmi2Error, "logStatusError", failure);
        return NULL;
    }
    if (first && loggingOn) {
        char text[MAX_TEXT + 32];
        snprintf(text, sizeof text, "Python: %s", chosen);
        report(functions, instanceName, fmi2OK, "logAll", text);
    }
    Instance *inst = calloc(1, sizeof *inst);
    if (!inst) {
        report(functions, instanceName, fmi2Error, "logStatusError", "out of memory");
        return NULL;
    }
    inst->host = functions;
    inst->debug = loggingOn ? 1 : 0;
    if (functions) inst->callbacks = *functions;
    inst->callbacks.logger = filter_logger;
    inst->callbacks.componentEnvironment = inst;
    inst->inner = target.fmi2Instantiate(instanceName, fmuType, fmuGUID, fmuResourceLocation,
                                         &inst->callbacks, visible, fmi2True);
    if (!inst->inner) {
        free(inst);
        return NULL;
    }
    return inst;
}

FMI2_Export void fmi2FreeInstance(fmi2Component c)
{
    Instance *inst = c;
    if (!inst) return;
    if (target.fmi2FreeInstance) target.fmi2FreeInstance(inst->inner);
    free(inst);
}

FMI2_Export fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n,
                                           const fmi2String categories[])
{
    Instance *inst = c;
    if (!inst || !target.fmi2SetDebugLogging) return fmi2Error;
    inst->debug = on ? 1 : 0;
    /* PythonFMU's own logging stays on (its errors must reach the host); the
     * categories, if any, still select the debug messages */
    return target.fmi2SetDebugLogging(inst->inner, fmi2True, on ? n : 0, on ? categories : NULL);
}

/* The rest: forwarded with PythonFMU's component; fmi2Error without a component. */
#define INNER(c) (((Instance *)(c))->inner)
#define FORWARD(name, params, args)                                        \
    FMI2_Export fmi2Status name params                                     \
    {                                                                      \
        if (!c || !target.name) return fmi2Error;                          \
        return target.name args;                                           \
    }

typedef const fmi2ValueReference *VRs;
FORWARD(fmi2SetupExperiment, (fmi2Component c, fmi2Boolean tolDef, fmi2Real tol, fmi2Real t0, fmi2Boolean stopDef, fmi2Real t1), (INNER(c), tolDef, tol, t0, stopDef, t1))
FORWARD(fmi2EnterInitializationMode, (fmi2Component c), (INNER(c)))
FORWARD(fmi2ExitInitializationMode, (fmi2Component c), (INNER(c)))
FORWARD(fmi2Terminate, (fmi2Component c), (INNER(c)))
FORWARD(fmi2Reset, (fmi2Component c), (INNER(c)))
FORWARD(fmi2GetReal, (fmi2Component c, VRs vr, size_t n, fmi2Real v[]), (INNER(c), vr, n, v))
FORWARD(fmi2GetInteger, (fmi2Component c, VRs vr, size_t n, fmi2Integer v[]), (INNER(c), vr, n, v))
FORWARD(fmi2GetBoolean, (fmi2Component c, VRs vr, size_t n, fmi2Boolean v[]), (INNER(c), vr, n, v))
FORWARD(fmi2GetString, (fmi2Component c, VRs vr, size_t n, fmi2String v[]), (INNER(c), vr, n, v))
FORWARD(fmi2SetReal, (fmi2Component c, VRs vr, size_t n, const fmi2Real v[]), (INNER(c), vr, n, v))
FORWARD(fmi2SetInteger, (fmi2Component c, VRs vr, size_t n, const fmi2Integer v[]), (INNER(c), vr, n, v))
FORWARD(fmi2SetBoolean, (fmi2Component c, VRs vr, size_t n, const fmi2Boolean v[]), (INNER(c), vr, n, v))
FORWARD(fmi2SetString, (fmi2Component c, VRs vr, size_t n, const fmi2String v[]), (INNER(c), vr, n, v))
FORWARD(fmi2GetFMUstate, (fmi2Component c, fmi2FMUstate *s), (INNER(c), s))
FORWARD(fmi2SetFMUstate, (fmi2Component c, fmi2FMUstate s), (INNER(c), s))
FORWARD(fmi2FreeFMUstate, (fmi2Component c, fmi2FMUstate *s), (INNER(c), s))
FORWARD(fmi2SerializedFMUstateSize, (fmi2Component c, fmi2FMUstate s, size_t *size), (INNER(c), s, size))
FORWARD(fmi2SerializeFMUstate, (fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t size), (INNER(c), s, b, size))
FORWARD(fmi2DeSerializeFMUstate, (fmi2Component c, const fmi2Byte b[], size_t size, fmi2FMUstate *s), (INNER(c), b, size, s))
FORWARD(fmi2GetDirectionalDerivative, (fmi2Component c, VRs u, size_t nu, VRs z, size_t nz, const fmi2Real dv[], fmi2Real dz[]), (INNER(c), u, nu, z, nz, dv, dz))
FORWARD(fmi2SetRealInputDerivatives, (fmi2Component c, VRs vr, size_t n, const fmi2Integer order[], const fmi2Real v[]), (INNER(c), vr, n, order, v))
FORWARD(fmi2GetRealOutputDerivatives, (fmi2Component c, VRs vr, size_t n, const fmi2Integer order[], fmi2Real v[]), (INNER(c), vr, n, order, v))
FORWARD(fmi2DoStep, (fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean noSetPrior), (INNER(c), t, h, noSetPrior))
FORWARD(fmi2CancelStep, (fmi2Component c), (INNER(c)))
FORWARD(fmi2GetStatus, (fmi2Component c, const fmi2StatusKind s, fmi2Status *v), (INNER(c), s, v))
FORWARD(fmi2GetRealStatus, (fmi2Component c, const fmi2StatusKind s, fmi2Real *v), (INNER(c), s, v))
FORWARD(fmi2GetIntegerStatus, (fmi2Component c, const fmi2StatusKind s, fmi2Integer *v), (INNER(c), s, v))
FORWARD(fmi2GetBooleanStatus, (fmi2Component c, const fmi2StatusKind s, fmi2Boolean *v), (INNER(c), s, v))
FORWARD(fmi2GetStringStatus, (fmi2Component c, const fmi2StatusKind s, fmi2String *v), (INNER(c), s, v))
