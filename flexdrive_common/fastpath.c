/* flexdrive_common._fastpath: the per-step affine maps of both FMUs in C.
 *
 * Affine: a fixed matrix M (its nonzero coefficients, row by row, in column
 * order) and a call  f(part, part, ...) -> list  that returns M x for x the
 * concatenation of the parts (each a float or a list/tuple of floats).
 *
 * The arithmetic is exactly that of flexdrive_common.fixed_linalg.compile_matvec, the
 * pure-Python fallback: each row starts with its first nonzero term and adds the others
 * left to right; exact zeros are skipped.  IEEE double multiplies and adds are
 * correctly rounded on every CPU, and nothing here is reordered or fused: the build
 * compiles this file with -ffp-contract=off and without -ffast-math (no FMA, no
 * reassociated sums; x86-64 has no FMA in its baseline anyway).  So the bits are those
 * of the Python fallback, on any CPU (docs/design.md, "Determinism").
 *
 * Horner: polynomials evaluated at one x as sensorless.trajectories._horner does.
 *
 * exp and tanh are flexdrive_common.fixed_math's, operation for operation (fdlibm's
 * reduction and rational approximation, the same constants as decimal literals, which C
 * and Python both round correctly): the same bits as the Python functions.
 *
 * It exists for speed only: a call costs about a tenth of a microsecond plus a
 * nanosecond a term, against ~50 ns a term in generated Python.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stddef.h>

#ifndef FASTPATH_SOURCE_SHA
#define FASTPATH_SOURCE_SHA "unknown"
#endif

typedef struct {
    PyObject_HEAD
    vectorcallfunc vectorcall;
    Py_ssize_t rows, cols, nnz;
    Py_ssize_t *rowptr; /* rows + 1 offsets into col/val */
    Py_ssize_t *col;
    double *val;
    double *x; /* the concatenated input, cols doubles */
} AffineObject;

static void Affine_dealloc(AffineObject *self) {
    PyMem_Free(self->rowptr);
    PyMem_Free(self->col);
    PyMem_Free(self->val);
    PyMem_Free(self->x);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* list[i] = v (a new float); -1 with an exception, the list then released. */
static int set_float(PyObject *list, Py_ssize_t i, double v) {
    PyObject *f = PyFloat_FromDouble(v);
    if (f == NULL) {
        Py_DECREF(list);
        return -1;
    }
    PyList_SET_ITEM(list, i, f);
    return 0;
}

/* Write one part into x[*n...]; -1 with an exception on a bad part or too many values. */
static int put_part(AffineObject *self, PyObject *part, Py_ssize_t *n) {
    if (PyFloat_CheckExact(part)) {
        if (*n >= self->cols) goto too_many;
        self->x[(*n)++] = PyFloat_AS_DOUBLE(part);
        return 0;
    }
    if (PyList_CheckExact(part) || PyTuple_CheckExact(part)) {
        Py_ssize_t m = PySequence_Fast_GET_SIZE(part);
        PyObject **items = PySequence_Fast_ITEMS(part);
        if (*n + m > self->cols) goto too_many;
        for (Py_ssize_t i = 0; i < m; ++i) {
            PyObject *it = items[i];
            double v = PyFloat_CheckExact(it) ? PyFloat_AS_DOUBLE(it) : PyFloat_AsDouble(it);
            if (v == -1.0 && PyErr_Occurred()) return -1;
            self->x[(*n)++] = v;
        }
        return 0;
    }
    {
        double v = PyFloat_AsDouble(part); /* an int, a numpy scalar */
        if (v == -1.0 && PyErr_Occurred()) {
            PyErr_Format(PyExc_TypeError, "Affine: a part must be a float or a list or tuple "
                         "of floats, not %.100s", Py_TYPE(part)->tp_name);
            return -1;
        }
        if (*n >= self->cols) goto too_many;
        self->x[(*n)++] = v;
        return 0;
    }
too_many:
    PyErr_Format(PyExc_ValueError, "Affine: more than %zd input values", self->cols);
    return -1;
}

static PyObject *Affine_vectorcall(PyObject *callable, PyObject *const *args, size_t nargsf,
                                   PyObject *kwnames) {
    AffineObject *self = (AffineObject *)callable;
    Py_ssize_t nargs = PyVectorcall_NARGS(nargsf);
    if (kwnames != NULL && PyTuple_GET_SIZE(kwnames) > 0) {
        PyErr_SetString(PyExc_TypeError, "Affine takes no keyword arguments");
        return NULL;
    }
    Py_ssize_t n = 0;
    for (Py_ssize_t a = 0; a < nargs; ++a)
        if (put_part(self, args[a], &n) < 0) return NULL;
    if (n != self->cols) {
        PyErr_Format(PyExc_ValueError, "Affine: %zd input values, the matrix has %zd columns",
                     n, self->cols);
        return NULL;
    }
    PyObject *out = PyList_New(self->rows);
    if (out == NULL) return NULL;
    const double *x = self->x, *val = self->val;
    const Py_ssize_t *col = self->col;
    for (Py_ssize_t r = 0; r < self->rows; ++r) {
        Py_ssize_t k = self->rowptr[r], end = self->rowptr[r + 1];
        double s = 0.0;
        if (k < end) {
            s = val[k] * x[col[k]];
            for (++k; k < end; ++k) s += val[k] * x[col[k]];
        }
        if (set_float(out, r, s) < 0) return NULL;
    }
    return out;
}

/* Affine(cols, rowptr, col, val): CSR of the nonzeros, column indices ascending per row. */
static PyObject *Affine_new(PyTypeObject *type, PyObject *args, PyObject *kwds) {
    Py_ssize_t cols;
    PyObject *rowptr, *col, *val;
    static char *kwlist[] = {"cols", "rowptr", "col", "val", NULL};
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "nO!O!O!", kwlist, &cols, &PyList_Type, &rowptr,
                                     &PyList_Type, &col, &PyList_Type, &val))
        return NULL;
    Py_ssize_t rows = PyList_GET_SIZE(rowptr) - 1, nnz = PyList_GET_SIZE(val);
    if (cols < 0 || rows < 0 || PyList_GET_SIZE(col) != nnz) {
        PyErr_SetString(PyExc_ValueError, "Affine: inconsistent sizes");
        return NULL;
    }
    AffineObject *self = (AffineObject *)type->tp_alloc(type, 0);
    if (self == NULL) return NULL;
    self->vectorcall = Affine_vectorcall;
    self->rows = rows;
    self->cols = cols;
    self->nnz = nnz;
    self->rowptr = PyMem_Malloc(sizeof(Py_ssize_t) * (size_t)(rows + 1));
    self->col = PyMem_Malloc(sizeof(Py_ssize_t) * (size_t)(nnz > 0 ? nnz : 1));
    self->val = PyMem_Malloc(sizeof(double) * (size_t)(nnz > 0 ? nnz : 1));
    self->x = PyMem_Malloc(sizeof(double) * (size_t)(cols > 0 ? cols : 1));
    if (!self->rowptr || !self->col || !self->val || !self->x) {
        Py_DECREF(self);
        return PyErr_NoMemory();
    }
    Py_ssize_t prev = 0;
    for (Py_ssize_t r = 0; r <= rows; ++r) {
        Py_ssize_t p = PyLong_AsSsize_t(PyList_GET_ITEM(rowptr, r));
        if (p == -1 && PyErr_Occurred()) goto fail;
        if (p < prev || p > nnz || (r == 0 && p != 0) || (r == rows && p != nnz)) {
            PyErr_SetString(PyExc_ValueError, "Affine: rowptr must rise from 0 to len(val)");
            goto fail;
        }
        self->rowptr[r] = prev = p;
    }
    for (Py_ssize_t k = 0; k < nnz; ++k) {
        Py_ssize_t c = PyLong_AsSsize_t(PyList_GET_ITEM(col, k));
        double v = PyFloat_AsDouble(PyList_GET_ITEM(val, k));
        if (PyErr_Occurred()) goto fail;
        if (c < 0 || c >= cols) {
            PyErr_Format(PyExc_ValueError, "Affine: column %zd outside 0..%zd", c, cols - 1);
            goto fail;
        }
        self->col[k] = c;
        self->val[k] = v;
    }
    return (PyObject *)self;
fail:
    Py_DECREF(self);
    return NULL;
}

static PyObject *Affine_get_shape(AffineObject *self, void *closure) {
    (void)closure;
    return Py_BuildValue("(nn)", self->rows, self->cols);
}

static PyObject *Affine_get_nnz(AffineObject *self, void *closure) {
    (void)closure;
    return PyLong_FromSsize_t(self->nnz);
}

static PyGetSetDef Affine_getset[] = {
    {"shape", (getter)Affine_get_shape, NULL, "(rows, columns) of the matrix", NULL},
    {"nnz", (getter)Affine_get_nnz, NULL, "nonzero coefficients", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyTypeObject AffineType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "flexdrive_common._fastpath.Affine",
    .tp_doc = PyDoc_STR("Affine(cols, rowptr, col, val): f(*parts) -> M @ concat(parts), "
                        "each row summed left to right over its nonzeros"),
    .tp_basicsize = sizeof(AffineObject),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_VECTORCALL,
    .tp_new = Affine_new,
    .tp_dealloc = (destructor)Affine_dealloc,
    .tp_call = PyVectorcall_Call,
    .tp_vectorcall_offset = offsetof(AffineObject, vectorcall),
    .tp_getset = Affine_getset,
};


/* --- Horner: polynomials (ascending coefficients) at one x, each as
 * sensorless.trajectories._horner evaluates it: c = a[-1]; c = a[i] + c * x downwards. */
typedef struct {
    PyObject_HEAD
    vectorcallfunc vectorcall;
    Py_ssize_t count;
    Py_ssize_t *start; /* count + 1 offsets into coef */
    double *coef;
} HornerObject;

static void Horner_dealloc(HornerObject *self) {
    PyMem_Free(self->start);
    PyMem_Free(self->coef);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyObject *Horner_vectorcall(PyObject *callable, PyObject *const *args, size_t nargsf,
                                   PyObject *kwnames) {
    HornerObject *self = (HornerObject *)callable;
    if (PyVectorcall_NARGS(nargsf) != 1 || (kwnames != NULL && PyTuple_GET_SIZE(kwnames) > 0)) {
        PyErr_SetString(PyExc_TypeError, "Horner takes one argument, x");
        return NULL;
    }
    double x = PyFloat_AsDouble(args[0]);
    if (x == -1.0 && PyErr_Occurred()) return NULL;
    PyObject *out = PyList_New(self->count);
    if (out == NULL) return NULL;
    for (Py_ssize_t p = 0; p < self->count; ++p) {
        Py_ssize_t lo = self->start[p], k = self->start[p + 1] - 1;
        double c = self->coef[k];
        for (--k; k >= lo; --k) c = self->coef[k] + c * x;
        if (set_float(out, p, c) < 0) return NULL;
    }
    return out;
}

/* Horner(polys): a list of coefficient lists, each ascending and not empty. */
static PyObject *Horner_new(PyTypeObject *type, PyObject *args, PyObject *kwds) {
    PyObject *polys;
    static char *kwlist[] = {"polys", NULL};
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "O!", kwlist, &PyList_Type, &polys)) return NULL;
    Py_ssize_t count = PyList_GET_SIZE(polys), total = 0;
    for (Py_ssize_t p = 0; p < count; ++p) {
        PyObject *c = PyList_GET_ITEM(polys, p);
        if (!PyList_Check(c) || PyList_GET_SIZE(c) == 0) {
            PyErr_SetString(PyExc_ValueError, "Horner: each polynomial is a non-empty list");
            return NULL;
        }
        total += PyList_GET_SIZE(c);
    }
    HornerObject *self = (HornerObject *)type->tp_alloc(type, 0);
    if (self == NULL) return NULL;
    self->vectorcall = Horner_vectorcall;
    self->count = count;
    self->start = PyMem_Malloc(sizeof(Py_ssize_t) * (size_t)(count + 1));
    self->coef = PyMem_Malloc(sizeof(double) * (size_t)(total > 0 ? total : 1));
    if (!self->start || !self->coef) {
        Py_DECREF(self);
        return PyErr_NoMemory();
    }
    Py_ssize_t k = 0;
    for (Py_ssize_t p = 0; p < count; ++p) {
        PyObject *c = PyList_GET_ITEM(polys, p);
        self->start[p] = k;
        for (Py_ssize_t i = 0; i < PyList_GET_SIZE(c); ++i) {
            double v = PyFloat_AsDouble(PyList_GET_ITEM(c, i));
            if (v == -1.0 && PyErr_Occurred()) {
                Py_DECREF(self);
                return NULL;
            }
            self->coef[k++] = v;
        }
    }
    self->start[count] = k;
    return (PyObject *)self;
}

static PyTypeObject HornerType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "flexdrive_common._fastpath.Horner",
    .tp_doc = PyDoc_STR("Horner(polys): f(x) -> [p(x) for p in polys], each by Horner's rule "
                        "from the highest coefficient down"),
    .tp_basicsize = sizeof(HornerObject),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_VECTORCALL,
    .tp_new = Horner_new,
    .tp_dealloc = (destructor)Horner_dealloc,
    .tp_call = PyVectorcall_Call,
    .tp_vectorcall_offset = offsetof(HornerObject, vectorcall),
};

/* --- fixed_math.exp and fixed_math.tanh, the same operations in the same order */
static const double LN2_HI = 6.93147180369123816490e-01, LN2_LO = 1.90821492927058770002e-10,
                    INVLN2 = 1.44269504088896338700e+00;
static const double P1 = 1.66666666666666019037e-01, P2 = -2.77777777770155933842e-03,
                    P3 = 6.61375632143793436117e-05, P4 = -1.65339022054652515390e-06,
                    P5 = 4.13813679705723846039e-08;

static double fixed_exp(double x) {
    if (x > 709.78) return HUGE_VAL;
    if (x < -745.2) return 0.0;
    double k = nearbyint(x * INVLN2); /* Python's round(): to nearest, ties to even */
    double hi = x - k * LN2_HI;
    double lo = k * LN2_LO;
    double r = hi - lo;
    double t = r * r;
    double c = r - t * (P1 + t * (P2 + t * (P3 + t * (P4 + t * P5))));
    double y = 1.0 - ((lo - (r * c) / (2.0 - c)) - hi);
    return ldexp(y, (int)k);
}

static double fixed_tanh(double x) {
    double a = fabs(x);
    if (a > 22.0) return copysign(1.0, x);
    if (a < 1e-9) return x;
    double e = fixed_exp(2.0 * a);
    return copysign((e - 1.0) / (e + 1.0), x);
}

static PyObject *float_arg(PyObject *const *args, Py_ssize_t nargs, const char *name, double *x) {
    if (nargs != 1) {
        PyErr_Format(PyExc_TypeError, "%s() takes one argument (%zd given)", name, nargs);
        return NULL;
    }
    *x = PyFloat_AsDouble(args[0]);
    if (*x == -1.0 && PyErr_Occurred()) return NULL;
    if (isnan(*x)) { /* as the Python functions, whose round() refuses NaN */
        PyErr_SetString(PyExc_ValueError, "cannot convert float NaN to integer");
        return NULL;
    }
    return Py_None;
}

static PyObject *py_exp(PyObject *module, PyObject *const *args, Py_ssize_t nargs) {
    (void)module;
    double x;
    if (float_arg(args, nargs, "exp", &x) == NULL) return NULL;
    return PyFloat_FromDouble(fixed_exp(x));
}

static PyObject *py_tanh(PyObject *module, PyObject *const *args, Py_ssize_t nargs) {
    (void)module;
    double x;
    if (float_arg(args, nargs, "tanh", &x) == NULL) return NULL;
    return PyFloat_FromDouble(fixed_tanh(x));
}

static PyMethodDef fastpath_methods[] = {
    {"exp", (PyCFunction)(void (*)(void))py_exp, METH_FASTCALL, "fixed_math.exp in C (same bits)"},
    {"tanh", (PyCFunction)(void (*)(void))py_tanh, METH_FASTCALL, "fixed_math.tanh in C (same bits)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef fastpath_module = {
    PyModuleDef_HEAD_INIT, "_fastpath",
    "The per-step affine maps, exp and tanh in C (flexdrive_common.native loads it).", -1,
    fastpath_methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__fastpath(void) {
    if (PyType_Ready(&AffineType) < 0 || PyType_Ready(&HornerType) < 0) return NULL;
    PyObject *m = PyModule_Create(&fastpath_module);
    if (m == NULL) return NULL;
    Py_INCREF(&AffineType);
    Py_INCREF(&HornerType);
    if (PyModule_AddObject(m, "Affine", (PyObject *)&AffineType) < 0 ||
        PyModule_AddObject(m, "Horner", (PyObject *)&HornerType) < 0 ||
        PyModule_AddStringConstant(m, "SOURCE_SHA", FASTPATH_SOURCE_SHA) < 0) {
        Py_DECREF(&AffineType);
        Py_DECREF(&HornerType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
