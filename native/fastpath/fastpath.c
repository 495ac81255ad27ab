/* faultplane_agent._fastpath: a publisher's plan of the common stages, in C.
 *
 * A Plan is what a publisher's publish hook hands each message to (its interceptor,
 * faultplane_agent.fast_plan builds it): the leading drop (independent or burst),
 * limit_rate, duplicate faults of the publisher's plan, then a single reorder or (as
 * the plan's last stage) a limit_bandwidth at a constant rate, each decided and counted
 * here with typed state, then the message published (once, twice per duplicate that
 * chose it, or not at all) through the plan of the stages after them (Python), or the
 * real publish. A reorder holds its chosen messages here (a HeldQueue per publisher and
 * fault, the type of every reorder line when this is built: the Python stage uses it
 * too) and releases them after the next ``hold``; a limit_bandwidth sizes a flat type's
 * message and reserves the link here, and hands a message that must wait to the Python
 * stage's hold (the link's line on the delay scheduler thread).
 *
 * The decisions are those of faultplane_agent.seeded and the stages, bit for bit: the
 * draws are fp_seeded.c's (the native shim's twin of seeded.py), the thresholds and
 * bases are computed by the Python side and handed in. The counters stay the faults'
 * Python dicts, and a fault's ``removed`` is read with its counts: everything from the
 * first decision to the last count runs under the GIL with no Python code in between
 * (no thread switch), as the Python path's straight-line counts do, so the counters taken
 * at a removal are final (a reorder's snapshot is made before that run, its count and
 * hold inside it, so a removal's drain finds every message counted as held). Only built
 * for, and used on, a CPython with the GIL (faultplane_agent.atomic.STRAIGHT_LINE_ATOMIC).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>

#include <stdint.h>
#include <time.h>

#include "fp_seeded.h"

enum op_kind { OP_DROP = 1, OP_LIMIT_RATE = 2, OP_DUPLICATE = 3, OP_REORDER = 4,
               OP_BANDWIDTH = 5 };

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
  PyObject * queue;      /* reorder: this publisher's HeldQueue of the fault */
  PyObject * snapshot;   /* reorder: (msg, seq, publish) -> the Held kept for later */
  uint64_t hold;         /* reorder: how many messages a held one waits behind */
  Py_ssize_t max_held;   /* reorder: the most held per publisher (then it passes) */
  PyObject * link;       /* limit_bandwidth: this publisher's Link (free_at, line) */
  double bytes_per_s;
  long queue_max;        /* limit_bandwidth: the FIFO's length */
  PyObject * layout_of;  /* cdr_size.flat_layout: type -> (layout, fixed) or None */
  PyObject * sizer;      /* limit_bandwidth.serialized_size, for any other message */
  PyObject * hold_fn;    /* (chain, msg, link, wait, publish): the stage's hold */
  PyObject * sized_type; /* the type whose layout is cached (NULL: none yet) */
  PyObject * layout;     /* its layout (a tuple), or None: the sizer sizes it */
  int fixed;             /* its size is fixed (padded to 4) */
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
static PyObject * str_msg;
static PyObject * str_reordered;
static PyObject * str_overflowed;
static PyObject * str_delayed;
static PyObject * str_free_at;
static PyObject * str_line;
static PyObject * str_in_flight;

/* A publisher's held messages of one reorder fault, in order, each with the count of
 * passed messages at which it is due (reorder.HeldLine's twin; the Reorderer uses this
 * type for every line, on both paths, when the extension is built). */
typedef struct {
  PyObject * item;
  uint64_t due;
} fp_held;

typedef struct {
  PyObject_HEAD
  fp_held * items;     /* a ring of cap slots from head */
  Py_ssize_t head;
  Py_ssize_t len;
  Py_ssize_t cap;
  uint64_t passed;     /* messages passed while something was held (only differences) */
} HeldQueue;

static PyTypeObject HeldQueueType;

static int queue_push(HeldQueue * q, PyObject * item, uint64_t hold)
{
  if (q->len == q->cap) {
    Py_ssize_t cap = q->cap ? q->cap * 2 : 8;
    fp_held * items = PyMem_Calloc((size_t)cap, sizeof(fp_held));
    if (items == NULL) {
      PyErr_NoMemory();
      return -1;
    }
    for (Py_ssize_t i = 0; i < q->len; ++i) {
      items[i] = q->items[(q->head + i) % q->cap];
    }
    PyMem_Free(q->items);
    q->items = items;
    q->head = 0;
    q->cap = cap;
  }
  fp_held * slot = &q->items[(q->head + q->len) % q->cap];
  slot->item = Py_NewRef(item);
  slot->due = q->passed + hold;
  q->len += 1;
  return 0;
}

static PyObject * queue_pop(HeldQueue * q)  /* a new reference; len > 0 */
{
  PyObject * item = q->items[q->head].item;
  q->items[q->head].item = NULL;
  q->head = (q->head + 1) % q->cap;
  q->len -= 1;
  return item;
}

/* One message passed: the held ones due right after it (a new list; NULL on error).
 * No Python code runs here. */
static PyObject * queue_passing(HeldQueue * q)
{
  if (q->len == 0) {
    return PyList_New(0);
  }
  q->passed += 1;
  Py_ssize_t n = 0;
  while (n < q->len && q->items[(q->head + n) % q->cap].due <= q->passed) {
    ++n;
  }
  PyObject * due = PyList_New(n);
  if (due == NULL) {
    q->passed -= 1;
    return NULL;
  }
  for (Py_ssize_t i = 0; i < n; ++i) {
    PyList_SET_ITEM(due, i, queue_pop(q));
  }
  return due;
}

static PyObject * HeldQueue_hold(HeldQueue * self, PyObject * const * args, Py_ssize_t nargs)
{
  if (nargs != 2) {
    PyErr_SetString(PyExc_TypeError, "hold(item, hold)");
    return NULL;
  }
  unsigned long long hold = PyLong_AsUnsignedLongLong(args[1]);
  if (hold == (unsigned long long)-1 && PyErr_Occurred()) {
    return NULL;
  }
  if (queue_push(self, args[0], (uint64_t)hold) < 0) {
    return NULL;
  }
  Py_RETURN_NONE;
}

static PyObject * HeldQueue_passing(HeldQueue * self, PyObject * unused)
{
  (void)unused;
  return queue_passing(self);
}

static PyObject * HeldQueue_take_all(HeldQueue * self, PyObject * unused)
{
  (void)unused;
  PyObject * all = PyList_New(self->len);
  if (all == NULL) {
    return NULL;
  }
  for (Py_ssize_t i = 0; self->len > 0; ++i) {
    PyList_SET_ITEM(all, i, queue_pop(self));
  }
  return all;
}

static Py_ssize_t HeldQueue_length(HeldQueue * self)
{
  return self->len;
}

static int HeldQueue_traverse(HeldQueue * self, visitproc visit, void * arg)
{
  for (Py_ssize_t i = 0; i < self->len; ++i) {
    Py_VISIT(self->items[(self->head + i) % self->cap].item);
  }
  return 0;
}

static int HeldQueue_clear(HeldQueue * self)
{
  while (self->len > 0) {
    PyObject * item = queue_pop(self);
    Py_DECREF(item);
  }
  return 0;
}

static void HeldQueue_dealloc(HeldQueue * self)
{
  PyObject_GC_UnTrack(self);
  HeldQueue_clear(self);
  PyMem_Free(self->items);
  Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyMethodDef HeldQueue_methods[] = {
  {"hold", (PyCFunction)(void (*)(void))HeldQueue_hold, METH_FASTCALL,
   "hold(item, hold): keep item until hold more messages passed."},
  {"passing", (PyCFunction)HeldQueue_passing, METH_NOARGS,
   "passing(): one message passed; the held items due right after it, in order."},
  {"take_all", (PyCFunction)HeldQueue_take_all, METH_NOARGS,
   "take_all(): every held item, in order; none held after."},
  {NULL, NULL, 0, NULL},
};

static PySequenceMethods HeldQueue_as_sequence = {
  .sq_length = (lenfunc)HeldQueue_length,
};

static PyTypeObject HeldQueueType = {
  PyVarObject_HEAD_INIT(NULL, 0)
  .tp_name = "faultplane_agent._fastpath.HeldQueue",
  .tp_doc = PyDoc_STR("One publisher's held messages of a reorder fault, in order."),
  .tp_basicsize = sizeof(HeldQueue),
  .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC,
  .tp_new = PyType_GenericNew,
  .tp_dealloc = (destructor)HeldQueue_dealloc,
  .tp_traverse = (traverseproc)HeldQueue_traverse,
  .tp_clear = (inquiry)HeldQueue_clear,
  .tp_methods = HeldQueue_methods,
  .tp_as_sequence = &HeldQueue_as_sequence,
};

/* holder.held_count += by (no Python code runs: a plain instance attribute). */
static int add_held_count(PyObject * holder, long by)
{
  PyObject * old = PyObject_GetAttr(holder, str_held_count);
  if (old == NULL) {
    return -1;
  }
  long value = PyLong_AsLong(old);
  Py_DECREF(old);
  if (value == -1 && PyErr_Occurred()) {
    return -1;
  }
  PyObject * updated = PyLong_FromLong(value + by);
  if (updated == NULL) {
    return -1;
  }
  int rc = PyObject_SetAttr(holder, str_held_count, updated);
  Py_DECREF(updated);
  return rc;
}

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

/* The copies of the message that leave the fast stages before a reorder or a
 * limit_bandwidth (0: consumed), -1 on error. *reorder: that op, which takes each copy
 * on (always the last op: a reorder's later stages have no form, a limit_bandwidth has
 * one only as the plan's last stage), else -1. */
static long decide(Plan * self, uint64_t seq, Py_ssize_t * reorder)
{
  long copies = 1;
  *reorder = -1;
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
      case OP_BANDWIDTH:
        *reorder = i;
        return copies;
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

/* msg on from the fast stages: through the later stages' plan, behind a draining delay's
 * backlog, or published. 0, -1 on error. */
static int emit(Plan * self, PyObject * const * args, PyObject * msg)
{
  PyObject * call[4] = {args[0], args[1], msg, args[3]};
  PyObject * r;
  if (self->rest != Py_None) {
    r = PyObject_Vectorcall(self->rest, call, 4, NULL);
  } else {
    PyObject * draining = PyObject_GetAttr(self->line, str_draining);
    if (draining == NULL) {
      return -1;
    }
    int behind = PyObject_IsTrue(draining);
    Py_DECREF(draining);
    if (behind < 0) {
      return -1;
    }
    r = behind ? PyObject_Vectorcall(self->behind, call, 4, NULL)  /* queued behind it */
               : PyObject_Vectorcall(args[3], &msg, 1, NULL);
  }
  if (r == NULL) {
    return -1;
  }
  Py_DECREF(r);
  return 0;
}

/* One copy through the reorder op (ReorderStage.on_publish with one fault): a chosen one
 * is held (its snapshot) unless the fault is removed or the line full; any other passes,
 * then the held ones due behind it. From the removed check to the hold or the pop no
 * Python code runs, so a removal's release_all sees every counted hold. 0, -1 on error. */
static int reorder_one(Plan * self, fp_op * op, PyObject * const * args, uint64_t seq)
{
  HeldQueue * queue = (HeldQueue *)op->queue;
  PyObject * held = NULL;
  if (fp_chooses(op->base, seq, op->threshold, op->all_)) {
    /* The snapshot first (Python code: a thread may switch), as the Python stage's. */
    held = PyObject_Vectorcall(op->snapshot, &args[1], 3, NULL);
    if (held == NULL) {
      return -1;
    }
  }
  int removed = is_removed(op->fault);
  if (removed < 0) {
    Py_XDECREF(held);
    return -1;
  }
  if (removed) {
    Py_XDECREF(held);
    return emit(self, args, args[2]);  /* the fault no longer applies */
  }
  if (held != NULL && queue->len < op->max_held) {
    int rc = add_count(op->counters, str_seen, 1);
    rc = rc < 0 ? rc : add_count(op->counters, str_reordered, 1);
    rc = rc < 0 ? rc : queue_push(queue, held, op->hold);
    rc = rc < 0 ? rc : add_held_count(op->holder, 1);
    Py_DECREF(held);
    return rc;
  }
  int rc = add_count(op->counters, str_seen, 1);
  if (held != NULL) {
    Py_DECREF(held);
    rc = rc < 0 ? rc : add_count(op->counters, str_overflowed, 1);
  }
  if (rc < 0) {
    return -1;
  }
  PyObject * due = NULL;
  if (queue->len > 0) {
    due = queue_passing(queue);
    if (due == NULL || add_held_count(op->holder, -PyList_GET_SIZE(due)) < 0) {
      Py_XDECREF(due);
      return -1;
    }
  }
  rc = emit(self, args, args[2]);
  for (Py_ssize_t i = 0; due != NULL && i < PyList_GET_SIZE(due); ++i) {
    if (rc < 0) {
      break;  /* an error: what is left is dropped with the list (logged by the caller) */
    }
    PyObject * msg = PyObject_GetAttr(PyList_GET_ITEM(due, i), str_msg);
    if (msg == NULL) {
      rc = -1;
      break;
    }
    rc = emit(self, args, msg);
    Py_DECREF(msg);
  }
  Py_XDECREF(due);
  return rc;
}


static Py_ssize_t align_up(Py_ssize_t offset, Py_ssize_t align)
{
  return offset + ((align - offset % align) % align);
}

/* cdr_size of a flat message (op->layout: per field a primitive's size or a string's
 * attribute name); -1 with an error, -2 without one when a field is not a str (then the
 * sizer sizes it). */
static Py_ssize_t flat_size(fp_op * op, PyObject * msg)
{
  Py_ssize_t offset = 0;
  Py_ssize_t n = PyTuple_GET_SIZE(op->layout);
  for (Py_ssize_t i = 0; i < n; ++i) {
    PyObject * item = PyTuple_GET_ITEM(op->layout, i);
    if (PyLong_Check(item)) {
      Py_ssize_t size = PyLong_AsSsize_t(item);
      offset = align_up(offset, size < 8 ? size : 8) + size;
      continue;
    }
    PyObject * value = PyObject_GetAttr(msg, item);
    if (value == NULL) {
      return -1;
    }
    if (!PyUnicode_CheckExact(value)) {
      Py_DECREF(value);
      return -2;
    }
    Py_ssize_t length;
    if (PyUnicode_IS_ASCII(value)) {
      length = PyUnicode_GET_LENGTH(value);
    } else if (PyUnicode_AsUTF8AndSize(value, &length) == NULL) {
      Py_DECREF(value);
      return -1;
    }
    Py_DECREF(value);
    offset = align_up(offset, 4) + 5 + length;
  }
  Py_ssize_t total = offset + 4;  /* the encapsulation header */
  return op->fixed ? align_up(total, 4) : total;
}

/* limit_bandwidth.serialized_size(msg): in C for bytes and flat types; -1 on error. */
static Py_ssize_t message_size(fp_op * op, PyObject * msg)
{
  if (PyBytes_Check(msg)) {
    return PyBytes_GET_SIZE(msg);
  }
  if ((PyObject *)Py_TYPE(msg) != op->sized_type) {
    PyObject * type = (PyObject *)Py_TYPE(msg);
    PyObject * found = PyObject_Vectorcall(op->layout_of, &type, 1, NULL);
    if (found == NULL) {
      return -1;
    }
    Py_CLEAR(op->layout);
    op->fixed = 0;
    if (PyTuple_Check(found) && PyTuple_GET_SIZE(found) == 2 &&
        PyTuple_Check(PyTuple_GET_ITEM(found, 0))) {
      op->layout = Py_NewRef(PyTuple_GET_ITEM(found, 0));
      op->fixed = PyObject_IsTrue(PyTuple_GET_ITEM(found, 1)) == 1;
    } else {
      op->layout = Py_NewRef(Py_None);
    }
    Py_DECREF(found);
    Py_XSETREF(op->sized_type, Py_NewRef(type));
  }
  if (op->layout != Py_None) {
    Py_ssize_t size = flat_size(op, msg);
    if (size != -2) {
      return size;
    }
  }
  PyObject * size = PyObject_Vectorcall(op->sizer, &msg, 1, NULL);
  if (size == NULL) {
    return -1;
  }
  Py_ssize_t value = PyLong_AsSsize_t(size);
  Py_DECREF(size);
  return value == -1 && PyErr_Occurred() ? -1 : value;
}

/* The link's reservation (BandwidthLimit.reserve, on both paths where this is built):
 * *wait 0 (the message goes now), > 0 (it waits that long), -1 (the FIFO of queue_max is
 * full). From reading free_at to writing it no Python code runs, so two reservations
 * never interleave (no lock: ``waiting`` is read before, as the Python path reads it
 * before a hold that comes after its lock). 0, -1 on error. */
static int reserve_on(PyObject * link, long waiting, double busy_s, double now,
                      long queue_max, double * wait)
{
  PyObject * free_obj = PyObject_GetAttr(link, str_free_at);
  if (free_obj == NULL) {
    return -1;
  }
  double free_at = PyFloat_AsDouble(free_obj);
  Py_DECREF(free_obj);
  if (free_at == -1.0 && PyErr_Occurred()) {
    return -1;
  }
  double next;
  if (free_at <= now && !waiting) {
    next = now + busy_s;
    *wait = 0.0;
  } else if (waiting >= queue_max) {
    *wait = -1.0;
    return 0;
  } else {
    double start = free_at > now ? free_at : now;
    next = start + busy_s;
    *wait = start - now;
    if (*wait == 0.0) {
      *wait = 1e-9;  /* behind a message due but not released yet: the line keeps order */
    }
  }
  PyObject * value = PyFloat_FromDouble(next);
  if (value == NULL) {
    return -1;
  }
  int rc = PyObject_SetAttr(link, str_free_at, value);
  Py_DECREF(value);
  return rc;
}

/* How many messages wait on the link's line (line.in_flight(): Python code). */
static long link_waiting(PyObject * link)
{
  PyObject * line = PyObject_GetAttr(link, str_line);
  if (line == NULL) {
    return -1;
  }
  PyObject * waiting = PyObject_VectorcallMethod(str_in_flight, &line, 1, NULL);
  Py_DECREF(line);
  if (waiting == NULL) {
    return -1;
  }
  long n = PyLong_AsLong(waiting);
  Py_DECREF(waiting);
  return n;
}

static int reserve_link(fp_op * op, Py_ssize_t size, double now, double * wait)
{
  long waiting = link_waiting(op->link);
  if (waiting < 0) {
    return -1;
  }
  return reserve_on(op->link, waiting, (double)size / op->bytes_per_s, now, op->queue_max,
                    wait);
}

/* One copy through the limit_bandwidth op (LimitBandwidthStage.on_publish): it goes now,
 * waits on the link's line (the stage's hold), or overflows. The counts as the Python
 * stage's, each with its fault's removed check. 0, -1 on error. */
static int bandwidth_one(Plan * self, fp_op * op, PyObject * const * args)
{
  PyObject * msg = args[2];
  Py_ssize_t size = message_size(op, msg);
  if (size < 0) {
    return -1;
  }
  double wait = 0.0;
  if (reserve_link(op, size, monotonic_s(), &wait) < 0) {
    return -1;
  }
  if (wait > 0.0) {
    PyObject * call[5] = {self->chain, msg, op->link, NULL, args[3]};
    call[3] = PyFloat_FromDouble(wait);
    if (call[3] == NULL) {
      return -1;
    }
    PyObject * r = PyObject_Vectorcall(op->hold_fn, call, 5, NULL);
    Py_DECREF(call[3]);
    if (r == NULL) {
      return -1;
    }
    Py_DECREF(r);
    return 0;
  }
  int removed = is_removed(op->fault);
  if (removed < 0) {
    return -1;
  }
  if (!removed && add_count(op->counters, str_seen, 1) < 0) {
    return -1;
  }
  if (wait < 0.0) {
    return removed || add_count(op->counters, str_overflowed, 1) == 0 ? 0 : -1;
  }
  return emit(self, args, msg);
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
  Py_ssize_t reorder;
  long copies = decide(self, (uint64_t)seq, &reorder);
  if (copies < 0) {
    return NULL;
  }
  for (long i = 0; i < copies; ++i) {
    int rc = reorder < 0 ? emit(self, args, args[2])
      : self->ops[reorder].kind == OP_BANDWIDTH ? bandwidth_one(self, &self->ops[reorder], args)
      : reorder_one(self, &self->ops[reorder], args, (uint64_t)seq);
    if (rc < 0) {
      return NULL;
    }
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
    Py_CLEAR(self->ops[i].queue);
    Py_CLEAR(self->ops[i].snapshot);
    Py_CLEAR(self->ops[i].link);
    Py_CLEAR(self->ops[i].layout_of);
    Py_CLEAR(self->ops[i].sizer);
    Py_CLEAR(self->ops[i].hold_fn);
    Py_CLEAR(self->ops[i].sized_type);
    Py_CLEAR(self->ops[i].layout);
  }
  PyMem_Free(self->ops);
  self->ops = NULL;
  self->n_ops = 0;
}

/* One op from its form: ("drop" | "duplicate", fault, base, threshold), the same with
 * (..., enter, stay) for a burst choice, ("limit_rate", fault, dues, stream, period,
 * forgiven), ("reorder", fault, base, threshold, reorderer, queue, hold, max_held,
 * snapshot). */
static int parse_op(PyObject * form, fp_op * op)
{
  if (!PyTuple_Check(form) || PyTuple_GET_SIZE(form) < 2) {
    PyErr_SetString(PyExc_TypeError, "faultplane fast plan: a form is a tuple (kind, fault, ...)");
    return -1;
  }
  PyObject * kind = PyTuple_GET_ITEM(form, 0);
  Py_ssize_t size = PyTuple_GET_SIZE(form);
  PyObject * fault = PyTuple_GET_ITEM(form, 1);
  if (PyUnicode_Check(kind) && PyUnicode_CompareWithASCIIString(kind, "reorder") == 0) {
    int unused = 0;
    if (size != 9 || !PyObject_TypeCheck(PyTuple_GET_ITEM(form, 5), &HeldQueueType) ||
        !PyCallable_Check(PyTuple_GET_ITEM(form, 8))) {
      PyErr_SetString(PyExc_TypeError,
                      "faultplane fast plan: (\"reorder\", fault, base, threshold, reorderer, "
                      "queue, hold, max_held, snapshot)");
      return -1;
    }
    op->kind = OP_REORDER;
    if (read_u64(PyTuple_GET_ITEM(form, 2), &op->base, &unused) < 0 ||
        read_u64(PyTuple_GET_ITEM(form, 3), &op->threshold, &op->all_) < 0) {
      return -1;
    }
    unsigned long long hold = PyLong_AsUnsignedLongLong(PyTuple_GET_ITEM(form, 6));
    Py_ssize_t max_held = PyLong_AsSsize_t(PyTuple_GET_ITEM(form, 7));
    if (PyErr_Occurred()) {
      return -1;
    }
    op->hold = (uint64_t)hold;
    op->max_held = max_held;
    op->holder = Py_NewRef(PyTuple_GET_ITEM(form, 4));
    op->queue = Py_NewRef(PyTuple_GET_ITEM(form, 5));
    op->snapshot = Py_NewRef(PyTuple_GET_ITEM(form, 8));
  } else if (PyUnicode_Check(kind) &&
             PyUnicode_CompareWithASCIIString(kind, "limit_bandwidth") == 0) {
    if (size != 8 || !PyCallable_Check(PyTuple_GET_ITEM(form, 5)) ||
        !PyCallable_Check(PyTuple_GET_ITEM(form, 6)) ||
        !PyCallable_Check(PyTuple_GET_ITEM(form, 7))) {
      PyErr_SetString(PyExc_TypeError,
                      "faultplane fast plan: (\"limit_bandwidth\", fault, link, "
                      "bytes_per_s, queue, layout_of, sizer, hold)");
      return -1;
    }
    op->kind = OP_BANDWIDTH;
    op->bytes_per_s = PyFloat_AsDouble(PyTuple_GET_ITEM(form, 3));
    op->queue_max = PyLong_AsLong(PyTuple_GET_ITEM(form, 4));
    if (PyErr_Occurred()) {
      return -1;
    }
    if (!(op->bytes_per_s > 0.0)) {
      PyErr_SetString(PyExc_ValueError, "faultplane fast plan: bytes_per_s > 0");
      return -1;
    }
    op->link = Py_NewRef(PyTuple_GET_ITEM(form, 2));
    op->layout_of = Py_NewRef(PyTuple_GET_ITEM(form, 5));
    op->sizer = Py_NewRef(PyTuple_GET_ITEM(form, 6));
    op->hold_fn = Py_NewRef(PyTuple_GET_ITEM(form, 7));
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
  static char * keywords[] = {"chain", "forms", "rest", "line", "behind", "stages", NULL};
  PyObject * chain, * forms, * rest, * line, * behind, * stages;
  if (!PyArg_ParseTupleAndKeywords(args, kwds, "OOOOOO", keywords, &chain, &forms, &rest,
                                   &line, &behind, &stages)) {
    return -1;
  }
  PyObject * seq = PySequence_Fast(forms, "faultplane fast plan: forms is a sequence");
  if (seq == NULL) {
    return -1;
  }
  clear_ops(self);
  Py_ssize_t n = PySequence_Fast_GET_SIZE(seq);
  self->ops = PyMem_Calloc((size_t)(n > 0 ? n : 1), sizeof(fp_op));
  if (self->ops == NULL) {
    Py_DECREF(seq);
    PyErr_NoMemory();
    return -1;
  }
  for (Py_ssize_t i = 0; i < n; ++i) {
    self->n_ops = i + 1;
    if (parse_op(PySequence_Fast_GET_ITEM(seq, i), &self->ops[i]) < 0) {
      Py_DECREF(seq);
      return -1;
    }
    if ((self->ops[i].kind == OP_REORDER || self->ops[i].kind == OP_BANDWIDTH) && i != n - 1) {
      Py_DECREF(seq);
      PyErr_SetString(PyExc_ValueError,
                      "faultplane fast plan: a reorder or limit_bandwidth is the last form");
      return -1;
    }
  }
  Py_DECREF(seq);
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
    Py_VISIT(self->ops[i].queue);
    Py_VISIT(self->ops[i].snapshot);
    Py_VISIT(self->ops[i].link);
    Py_VISIT(self->ops[i].layout_of);
    Py_VISIT(self->ops[i].sizer);
    Py_VISIT(self->ops[i].hold_fn);
    Py_VISIT(self->ops[i].sized_type);
    Py_VISIT(self->ops[i].layout);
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
  .tp_doc = PyDoc_STR("A publisher's plan of its leading drop, limit_rate, duplicate, reorder "
                      "and limit_bandwidth faults."),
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

/* reserve(link, waiting, busy_s, now, queue): reserve_on for the Python stage. */
static PyObject * fastpath_reserve(PyObject * module, PyObject * const * args, Py_ssize_t nargs)
{
  (void)module;
  if (nargs != 5) {
    PyErr_SetString(PyExc_TypeError, "reserve(link, waiting, busy_s, now, queue)");
    return NULL;
  }
  long waiting = PyLong_AsLong(args[1]);
  double busy_s = PyFloat_AsDouble(args[2]);
  double now = PyFloat_AsDouble(args[3]);
  long queue_max = PyLong_AsLong(args[4]);
  if (PyErr_Occurred()) {
    return NULL;
  }
  double wait = 0.0;
  if (reserve_on(args[0], waiting, busy_s, now, queue_max, &wait) < 0) {
    return NULL;
  }
  return PyFloat_FromDouble(wait);
}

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
  {"reserve", (PyCFunction)(void (*)(void))fastpath_reserve, METH_FASTCALL,
   "reserve(link, waiting, busy_s, now, queue): a limit_bandwidth link's wait (-1: full)."},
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
  str_msg = PyUnicode_InternFromString("msg");
  str_reordered = PyUnicode_InternFromString("reordered");
  str_overflowed = PyUnicode_InternFromString("overflowed");
  str_delayed = PyUnicode_InternFromString("delayed");
  str_free_at = PyUnicode_InternFromString("free_at");
  str_line = PyUnicode_InternFromString("line");
  str_in_flight = PyUnicode_InternFromString("in_flight");
  if (str_removed == NULL || str_draining == NULL || str_seen == NULL || str_dropped == NULL ||
      str_duplicated == NULL || str_held_count == NULL || str_msg == NULL ||
      str_reordered == NULL || str_overflowed == NULL || str_delayed == NULL ||
      str_free_at == NULL || str_line == NULL || str_in_flight == NULL) {
    return NULL;
  }
  if (PyType_Ready(&PlanType) < 0 || PyType_Ready(&HeldQueueType) < 0) {
    return NULL;
  }
  PyObject * module = PyModule_Create(&fastpath_module);
  if (module == NULL) {
    return NULL;
  }
  if (PyModule_AddObjectRef(module, "Plan", (PyObject *)&PlanType) < 0 ||
      PyModule_AddObjectRef(module, "HeldQueue", (PyObject *)&HeldQueueType) < 0) {
    Py_DECREF(module);
    return NULL;
  }
  return module;
}
