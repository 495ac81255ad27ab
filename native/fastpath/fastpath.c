/* faultplane_agent._fastpath: a publisher's plan of the common stages, in C.
 *
 * A Plan is what a publisher's publish hook hands each message to (its interceptor,
 * faultplane_agent.fast_plan builds it): the leading drop (independent or burst),
 * limit_rate, duplicate and reorder faults of the publisher's plan, each decided and
 * counted here with typed state, then the message published (once, twice per duplicate
 * that chose it, or not at all) through the plan of the stages after them (Python), or
 * the real publish. A reorder decides here only the message it passes straight through
 * (not chosen, nothing held): any other it hands to the Python plan from that fault on.
 *
 * The decisions are those of faultplane_agent.seeded and the stages, bit for bit: the
 * draws are fp_seeded.c's (the native shim's twin of seeded.py), the thresholds and
 * bases are computed by the Python side and handed in. The counters stay the faults'
 * Python dicts, and a fault's ``removed`` is read with its counts: everything from the
 * first decision to the last count runs under the GIL with no Python code in between
 * (no thread switch), as the Python path's straight-line counts do, so the counters taken
 * at a removal are final. Only built for, and used on, a CPython with the GIL
 * (faultplane_agent.atomic.STRAIGHT_LINE_ATOMIC).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>

#include <stdint.h>
#include <time.h>

#include "fp_seeded.h"

enum op_kind { OP_DROP = 1, OP_LIMIT_RATE = 2, OP_DUPLICATE = 3, OP_REORDER = 4 };

typedef struct {
  int kind;
  PyObject * fault;      /* the InstalledFault (its ``removed``) */
  PyObject * counters;   /* its counters dict */
  uint64_t base;         /* the publisher's identity base for this fault's choice */
  uint64_t threshold;    /* int(rate * 2**64); all_: every draw is below it */
  int all_;
  int burst;             /* the Gilbert chain of seeded.BurstChoice, else independent */
  uint64_t enter;        /* burst: the bad state's entry and staying thresholds */
  int enter_all;
  uint64_t stay;
  int stay_all;
  uint64_t last_seq;     /* burst: the latest message whose state is known, and it */
  int last_state;
  PyObject * dues;       /* limit_rate: the bucket's due times per stream */
  PyObject * stream;     /* limit_rate: this publisher's key in dues */
  double period;
  double forgiven;       /* FORGIVEN_PERIODS * period, as the Python side computes it */
  PyObject * holder;     /* reorder: the Reorderer (its ``held_count``) */
  PyObject * tail;       /* on_publish of the Python plan from this fault on */
} fp_op;

typedef struct {
  PyObject_HEAD
  fp_op * ops;
  Py_ssize_t n_ops;
  PyObject * chain;       /* the TopicChain (what the fault table checks a plan by) */
  PyObject * rest;        /* on_publish of the plan of the later stages, or None */
  PyObject * line;        /* the chain's DelayLine (its ``draining``) */
  PyObject * behind;      /* while the line drains: called (entry, seq, msg, publish) */
  PyObject * stages;      /* the stages handled here (for introspection) */
} Plan;

static PyObject * str_removed;
static PyObject * str_draining;
static PyObject * str_seen;
static PyObject * str_dropped;
static PyObject * str_duplicated;
static PyObject * str_held_count;

/* counters[name] += by; -1 with an exception set on failure. */
static int add_count(PyObject * counters, PyObject * name, long by)
{
  PyObject * old = PyDict_GetItemWithError(counters, name);  /* borrowed */
  long value = 0;
  if (old != NULL) {
    value = PyLong_AsLong(old);
    if (value == -1 && PyErr_Occurred()) {
      return -1;
    }
  } else if (PyErr_Occurred()) {
    return -1;
  }
  PyObject * updated = PyLong_FromLong(value + by);
  if (updated == NULL) {
    return -1;
  }
  int rc = PyDict_SetItem(counters, name, updated);
  Py_DECREF(updated);
  return rc;
}

/* 1 if the fault was removed, 0 if not, -1 on error. */
static int is_removed(PyObject * fault)
{
  PyObject * removed = PyObject_GetAttr(fault, str_removed);
  if (removed == NULL) {
    return -1;
  }
  int truth = PyObject_IsTrue(removed);
  Py_DECREF(removed);
  return truth;
}

/* seeded.BurstChoice's state of message seq: that of the last forcing draw at or before
 * it (message 1: its draw against the rate; there is no message 0). */
static int burst_forced(const fp_op * op, uint64_t k)
{
  if (k == 0) {
    return 0;
  }
  uint64_t u = fp_mix64(op->base ^ k);
  if (k == 1) {
    return op->all_ || u < op->threshold;
  }
  if (op->enter_all || u < op->enter) {
    return 1;
  }
  if (!op->stay_all && u >= op->stay) {
    return 0;
  }
  return -1;
}

static int burst_chooses(fp_op * op, uint64_t seq)
{
  if (op->all_) {
    return 1;
  }
  if (seq == op->last_seq && seq != 0) {
    return op->last_state;
  }
  /* Back from seq to the first forcing draw; past a known state it is that state. */
  uint64_t stop = (op->last_seq != 0 && seq > op->last_seq) ? op->last_seq : 0;
  int state = -1;
  for (uint64_t k = seq; k > stop; --k) {
    state = burst_forced(op, k);
    if (state >= 0) {
      break;
    }
  }
  if (state < 0) {
    state = stop != 0 ? op->last_state : 0;
  }
  if (seq > op->last_seq) {
    op->last_seq = seq;
    op->last_state = state;
  }
  return state;
}

static double monotonic_s(void)
{
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);  /* time.monotonic()'s clock on Linux */
  return (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
}

/* limit_rate.RateBucket.admits for this publisher's stream: 1, 0, -1 on error. */
static int rate_admits(fp_op * op, double now)
{
  PyObject * found = PyDict_GetItemWithError(op->dues, op->stream);  /* borrowed */
  double next;
  if (found == NULL) {
    if (PyErr_Occurred()) {
      return -1;
    }
    next = now + op->period;
  } else {
    double due = PyFloat_AsDouble(found);
    if (due == -1.0 && PyErr_Occurred()) {
      return -1;
    }
    if (now < due) {
      return 0;
    }
    double forgiven = now - op->forgiven;
    next = (due > forgiven ? due : forgiven) + op->period;
  }
  PyObject * value = PyFloat_FromDouble(next);
  if (value == NULL) {
    return -1;
  }
  int rc = PyDict_SetItem(op->dues, op->stream, value);
  Py_DECREF(value);
  return rc < 0 ? -1 : 1;
}

/* The copies of the message that leave the fast stages (0: consumed), -1 on error.
 * *handoff: the op whose Python tail takes the copies on from it (-1: none). */
static long decide(Plan * self, uint64_t seq, Py_ssize_t * handoff)
{
  long copies = 1;
  *handoff = -1;
  double now = -1.0;
  for (Py_ssize_t i = 0; i < self->n_ops; ++i) {
    fp_op * op = &self->ops[i];
    int chosen;
    switch (op->kind) {
      case OP_DROP:
      case OP_DUPLICATE:
        chosen = op->burst ? burst_chooses(op, seq) :
          fp_chooses(op->base, seq, op->threshold, op->all_);
        break;
      case OP_REORDER:
        /* Only the usual case here: not chosen, and nothing held behind which it would
         * release messages; else the reorder stage runs in Python from this fault on. */
        if (fp_chooses(op->base, seq, op->threshold, op->all_)) {
          *handoff = i;
          return copies;
        }
        {
          PyObject * held = PyObject_GetAttr(op->holder, str_held_count);
          if (held == NULL) {
            return -1;
          }
          int holding = PyObject_IsTrue(held);
          Py_DECREF(held);
          if (holding < 0) {
            return -1;
          }
          if (holding) {
            *handoff = i;
            return copies;
          }
        }
        chosen = 0;
        break;
      case OP_LIMIT_RATE:
        if (now < 0.0) {
          now = monotonic_s();
        }
        chosen = rate_admits(op, now);
        if (chosen < 0) {
          return -1;
        }
        chosen = !chosen;  /* "chosen" here: dropped */
        break;
      default:
        PyErr_SetString(PyExc_SystemError, "faultplane fast plan: unknown op");
        return -1;
    }
    int removed = is_removed(op->fault);
    if (removed < 0) {
      return -1;
    }
    if (removed) {
      continue;  /* as count_choice's False: the fault no longer applies */
    }
    if (op->kind == OP_REORDER) {  /* passed straight through: seen, each copy */
      if (add_count(op->counters, str_seen, copies) < 0) {
        return -1;
      }
      continue;
    }
    if (op->kind == OP_DUPLICATE) {
      /* duplicate's _copies: every copy that reaches it is seen, each duplicated if chosen */
      if (add_count(op->counters, str_seen, copies) < 0) {
        return -1;
      }
      if (chosen) {
        if (add_count(op->counters, str_duplicated, copies) < 0) {
          return -1;
        }
        copies *= 2;
      }
      continue;
    }
    if (add_count(op->counters, str_seen, 1) < 0) {
      return -1;
    }
    if (chosen) {
      if (add_count(op->counters, str_dropped, 1) < 0) {
        return -1;
      }
      return 0;
    }
  }
  return copies;
}

/* on_publish(entry, seq, msg, publish): the interceptor's call from the publish hook. */
static PyObject * Plan_on_publish(Plan * self, PyObject * const * args, Py_ssize_t nargs)
{
  if (nargs != 4) {
    PyErr_SetString(PyExc_TypeError, "on_publish(entry, seq, msg, publish)");
    return NULL;
  }
  unsigned long long seq = PyLong_AsUnsignedLongLong(args[1]);
  if (seq == (unsigned long long)-1 && PyErr_Occurred()) {
    return NULL;
  }
  Py_ssize_t handoff;
  long copies = decide(self, (uint64_t)seq, &handoff);
  if (copies < 0) {
    return NULL;
  }
  if (handoff >= 0) {
    for (long i = 0; i < copies; ++i) {
      PyObject * r = PyObject_Vectorcall(self->ops[handoff].tail, args, 4, NULL);
      if (r == NULL) {
        return NULL;
      }
      Py_DECREF(r);
    }
    Py_RETURN_NONE;
  }
  PyObject * publish = args[3];
  if (self->rest == Py_None) {
    PyObject * draining = PyObject_GetAttr(self->line, str_draining);
    if (draining == NULL) {
      return NULL;
    }
    int behind = PyObject_IsTrue(draining);
    Py_DECREF(draining);
    if (behind < 0) {
      return NULL;
    }
    if (!behind) {
      for (long i = 0; i < copies; ++i) {
        PyObject * r = PyObject_Vectorcall(publish, &args[2], 1, NULL);
        if (r == NULL) {
          return NULL;
        }
        Py_DECREF(r);
      }
      Py_RETURN_NONE;
    }
    for (long i = 0; i < copies; ++i) {  /* queued behind the backlog a removed delay drains */
      PyObject * r = PyObject_Vectorcall(self->behind, args, 4, NULL);
      if (r == NULL) {
        return NULL;
      }
      Py_DECREF(r);
    }
    Py_RETURN_NONE;
  }
  for (long i = 0; i < copies; ++i) {
    PyObject * r = PyObject_Vectorcall(self->rest, args, 4, NULL);
    if (r == NULL) {
      return NULL;
    }
    Py_DECREF(r);
  }
  Py_RETURN_NONE;
}

static int read_u64(PyObject * value, uint64_t * out, int * all)
{
  /* A threshold from seeded.threshold: 2**64 and above means every draw is below it. */
  int overflow = 0;
  long long as_signed = PyLong_AsLongLongAndOverflow(value, &overflow);
  if (as_signed == -1 && !overflow && PyErr_Occurred()) {
    return -1;
  }
  if (!overflow && as_signed < 0) {
    PyErr_SetString(PyExc_ValueError, "faultplane fast plan: a negative threshold");
    return -1;
  }
  unsigned long long u = PyLong_AsUnsignedLongLong(value);
  if (u == (unsigned long long)-1 && PyErr_Occurred()) {
    if (!PyErr_ExceptionMatches(PyExc_OverflowError)) {
      return -1;
    }
    PyErr_Clear();
    *out = UINT64_MAX;
    *all = 1;
    return 0;
  }
  *out = (uint64_t)u;
  *all = 0;
  return 0;
}

static void clear_ops(Plan * self)
{
  for (Py_ssize_t i = 0; i < self->n_ops; ++i) {
    Py_CLEAR(self->ops[i].fault);
    Py_CLEAR(self->ops[i].counters);
    Py_CLEAR(self->ops[i].dues);
    Py_CLEAR(self->ops[i].stream);
    Py_CLEAR(self->ops[i].holder);
    Py_CLEAR(self->ops[i].tail);
  }
  PyMem_Free(self->ops);
  self->ops = NULL;
  self->n_ops = 0;
}

/* One op from its form: ("drop" | "duplicate", fault, base, threshold), the same with
 * (..., enter, stay) for a burst choice, ("limit_rate", fault, dues, stream, period,
 * forgiven), ("reorder", fault, base, threshold, reorderer); and tail, the on_publish of
 * the Python plan from this fault on (what a reorder hands a message it holds or
 * releases behind to). */
static int parse_op(PyObject * form, PyObject * tail, fp_op * op)
{
  if (!PyTuple_Check(form) || PyTuple_GET_SIZE(form) < 2) {
    PyErr_SetString(PyExc_TypeError, "faultplane fast plan: a form is a tuple (kind, fault, ...)");
    return -1;
  }
  if (!PyCallable_Check(tail)) {
    PyErr_SetString(PyExc_TypeError, "faultplane fast plan: a tail is callable");
    return -1;
  }
  PyObject * kind = PyTuple_GET_ITEM(form, 0);
  Py_ssize_t size = PyTuple_GET_SIZE(form);
  PyObject * fault = PyTuple_GET_ITEM(form, 1);
  op->tail = Py_NewRef(tail);
  if (PyUnicode_Check(kind) && PyUnicode_CompareWithASCIIString(kind, "reorder") == 0) {
    int unused = 0;
    if (size != 5) {
      PyErr_SetString(PyExc_TypeError,
                      "faultplane fast plan: (\"reorder\", fault, base, threshold, reorderer)");
      return -1;
    }
    op->kind = OP_REORDER;
    if (read_u64(PyTuple_GET_ITEM(form, 2), &op->base, &unused) < 0 ||
        read_u64(PyTuple_GET_ITEM(form, 3), &op->threshold, &op->all_) < 0) {
      return -1;
    }
    op->holder = Py_NewRef(PyTuple_GET_ITEM(form, 4));
  } else if (PyUnicode_Check(kind) &&
             PyUnicode_CompareWithASCIIString(kind, "limit_rate") == 0) {
    if (size != 6 || !PyDict_Check(PyTuple_GET_ITEM(form, 2))) {
      PyErr_SetString(PyExc_TypeError,
                      "faultplane fast plan: (\"limit_rate\", fault, dues, stream, period, forgiven)");
      return -1;
    }
    op->kind = OP_LIMIT_RATE;
    op->period = PyFloat_AsDouble(PyTuple_GET_ITEM(form, 4));
    op->forgiven = PyFloat_AsDouble(PyTuple_GET_ITEM(form, 5));
    if (PyErr_Occurred()) {
      return -1;
    }
    op->dues = Py_NewRef(PyTuple_GET_ITEM(form, 2));
    op->stream = Py_NewRef(PyTuple_GET_ITEM(form, 3));
  } else {
    int duplicate = PyUnicode_Check(kind) &&
      PyUnicode_CompareWithASCIIString(kind, "duplicate") == 0;
    int drop = PyUnicode_Check(kind) && PyUnicode_CompareWithASCIIString(kind, "drop") == 0;
    if (!(duplicate || drop) || (size != 4 && size != 6)) {
      PyErr_SetString(PyExc_ValueError, "faultplane fast plan: unknown form");
      return -1;
    }
    op->kind = duplicate ? OP_DUPLICATE : OP_DROP;
    op->burst = size == 6;
    int unused = 0;
    if (read_u64(PyTuple_GET_ITEM(form, 2), &op->base, &unused) < 0 ||
        read_u64(PyTuple_GET_ITEM(form, 3), &op->threshold, &op->all_) < 0) {
      return -1;
    }
    if (unused) {
      PyErr_SetString(PyExc_ValueError, "faultplane fast plan: a base above 64 bits");
      return -1;
    }
    if (op->burst && (read_u64(PyTuple_GET_ITEM(form, 4), &op->enter, &op->enter_all) < 0 ||
                      read_u64(PyTuple_GET_ITEM(form, 5), &op->stay, &op->stay_all) < 0)) {
      return -1;
    }
  }
  PyObject * counters = PyObject_GetAttrString(fault, "counters");
  if (counters == NULL) {
    return -1;
  }
  if (!PyDict_Check(counters)) {
    Py_DECREF(counters);
    PyErr_SetString(PyExc_TypeError, "faultplane fast plan: a fault's counters are a dict");
    return -1;
  }
  op->counters = counters;
  op->fault = Py_NewRef(fault);
  return 0;
}

static int Plan_init(Plan * self, PyObject * args, PyObject * kwds)
{
  static char * keywords[] = {"chain", "forms", "tails", "rest", "line", "behind", "stages",
                              NULL};
  PyObject * chain, * forms, * tails, * rest, * line, * behind, * stages;
  if (!PyArg_ParseTupleAndKeywords(args, kwds, "OOOOOOO", keywords, &chain, &forms, &tails,
                                   &rest, &line, &behind, &stages)) {
    return -1;
  }
  PyObject * seq = PySequence_Fast(forms, "faultplane fast plan: forms is a sequence");
  if (seq == NULL) {
    return -1;
  }
  PyObject * tail_seq = PySequence_Fast(tails, "faultplane fast plan: tails is a sequence");
  if (tail_seq == NULL) {
    Py_DECREF(seq);
    return -1;
  }
  if (PySequence_Fast_GET_SIZE(tail_seq) != PySequence_Fast_GET_SIZE(seq)) {
    Py_DECREF(seq);
    Py_DECREF(tail_seq);
    PyErr_SetString(PyExc_ValueError, "faultplane fast plan: one tail per form");
    return -1;
  }
  clear_ops(self);
  Py_ssize_t n = PySequence_Fast_GET_SIZE(seq);
  self->ops = PyMem_Calloc((size_t)(n > 0 ? n : 1), sizeof(fp_op));
  if (self->ops == NULL) {
    Py_DECREF(seq);
    Py_DECREF(tail_seq);
    PyErr_NoMemory();
    return -1;
  }
  for (Py_ssize_t i = 0; i < n; ++i) {
    self->n_ops = i + 1;
    if (parse_op(PySequence_Fast_GET_ITEM(seq, i), PySequence_Fast_GET_ITEM(tail_seq, i),
                 &self->ops[i]) < 0) {
      Py_DECREF(seq);
      Py_DECREF(tail_seq);
      return -1;
    }
  }
  Py_DECREF(seq);
  Py_DECREF(tail_seq);
  if (rest != Py_None && !PyCallable_Check(rest)) {
    PyErr_SetString(PyExc_TypeError, "faultplane fast plan: rest is callable or None");
    return -1;
  }
  if (!PyCallable_Check(behind)) {
    PyErr_SetString(PyExc_TypeError, "faultplane fast plan: behind is callable");
    return -1;
  }
  Py_XSETREF(self->chain, Py_NewRef(chain));
  Py_XSETREF(self->rest, Py_NewRef(rest));
  Py_XSETREF(self->line, Py_NewRef(line));
  Py_XSETREF(self->behind, Py_NewRef(behind));
  Py_XSETREF(self->stages, Py_NewRef(stages));
  return 0;
}

static int Plan_traverse(Plan * self, visitproc visit, void * arg)
{
  for (Py_ssize_t i = 0; i < self->n_ops; ++i) {
    Py_VISIT(self->ops[i].fault);
    Py_VISIT(self->ops[i].counters);
    Py_VISIT(self->ops[i].dues);
    Py_VISIT(self->ops[i].stream);
    Py_VISIT(self->ops[i].holder);
    Py_VISIT(self->ops[i].tail);
  }
  Py_VISIT(self->chain);
  Py_VISIT(self->rest);
  Py_VISIT(self->line);
  Py_VISIT(self->behind);
  Py_VISIT(self->stages);
  return 0;
}

static int Plan_clear(Plan * self)
{
  clear_ops(self);
  Py_CLEAR(self->chain);
  Py_CLEAR(self->rest);
  Py_CLEAR(self->line);
  Py_CLEAR(self->behind);
  Py_CLEAR(self->stages);
  return 0;
}

static void Plan_dealloc(Plan * self)
{
  PyObject_GC_UnTrack(self);
  Plan_clear(self);
  Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyMethodDef Plan_methods[] = {
  {"on_publish", (PyCFunction)(void (*)(void))Plan_on_publish, METH_FASTCALL,
   "on_publish(entry, seq, msg, publish): decide, count, publish what is left."},
  {NULL, NULL, 0, NULL},
};

static PyMemberDef Plan_members[] = {
  {"chain", T_OBJECT, offsetof(Plan, chain), READONLY, "the topic chain"},
  {"stages", T_OBJECT, offsetof(Plan, stages), READONLY,
   "the stages decided here, with their faults"},
  {"rest", T_OBJECT, offsetof(Plan, rest), READONLY,
   "on_publish of the plan of the stages after them (None: none)"},
  {NULL, 0, 0, 0, NULL},
};

static PyTypeObject PlanType = {
  PyVarObject_HEAD_INIT(NULL, 0)
  .tp_name = "faultplane_agent._fastpath.Plan",
  .tp_doc = PyDoc_STR("A publisher's plan of its leading drop, limit_rate and duplicate faults."),
  .tp_basicsize = sizeof(Plan),
  .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC,
  .tp_new = PyType_GenericNew,
  .tp_init = (initproc)Plan_init,
  .tp_dealloc = (destructor)Plan_dealloc,
  .tp_traverse = (traverseproc)Plan_traverse,
  .tp_clear = (inquiry)Plan_clear,
  .tp_methods = Plan_methods,
  .tp_members = Plan_members,
};

/* chooses(base, seq, threshold): fp_chooses, for the parity tests. */
static PyObject * fastpath_chooses(PyObject * module, PyObject * const * args, Py_ssize_t nargs)
{
  (void)module;
  if (nargs != 3) {
    PyErr_SetString(PyExc_TypeError, "chooses(base, seq, threshold)");
    return NULL;
  }
  uint64_t base, seq, threshold;
  int unused, all;
  if (read_u64(args[0], &base, &unused) < 0 || read_u64(args[1], &seq, &unused) < 0 ||
      read_u64(args[2], &threshold, &all) < 0) {
    return NULL;
  }
  return PyBool_FromLong(fp_chooses(base, seq, threshold, all));
}

static PyMethodDef module_methods[] = {
  {"chooses", (PyCFunction)(void (*)(void))fastpath_chooses, METH_FASTCALL,
   "chooses(base, seq, threshold): whether seeded.SeededChoice chooses message seq."},
  {NULL, NULL, 0, NULL},
};

static struct PyModuleDef fastpath_module = {
  PyModuleDef_HEAD_INIT,
  .m_name = "faultplane_agent._fastpath",
  .m_doc = PyDoc_STR("The per-message path of a publisher's common stages, in C."),
  .m_size = -1,
  .m_methods = module_methods,
};

PyMODINIT_FUNC PyInit__fastpath(void)
{
  str_removed = PyUnicode_InternFromString("removed");
  str_draining = PyUnicode_InternFromString("draining");
  str_seen = PyUnicode_InternFromString("seen");
  str_dropped = PyUnicode_InternFromString("dropped");
  str_duplicated = PyUnicode_InternFromString("duplicated");
  str_held_count = PyUnicode_InternFromString("held_count");
  if (str_removed == NULL || str_draining == NULL || str_seen == NULL || str_dropped == NULL ||
      str_duplicated == NULL || str_held_count == NULL) {
    return NULL;
  }
  if (PyType_Ready(&PlanType) < 0) {
    return NULL;
  }
  PyObject * module = PyModule_Create(&fastpath_module);
  if (module == NULL) {
    return NULL;
  }
  if (PyModule_AddObjectRef(module, "Plan", (PyObject *)&PlanType) < 0) {
    Py_DECREF(module);
    return NULL;
  }
  return module;
}
