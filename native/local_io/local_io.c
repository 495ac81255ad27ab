/* faultplane_agent._local_io: the agent's end of the local command socket, in C.
 *
 * serve() is LocalCommandClient's loop (faultplane_agent.local_commands) without the
 * Python around each command: it blocks in recv() with the GIL released, cuts the
 * stream into frames (protocol.LocalFrameReader's framing: a 4-byte big-endian length,
 * then a JSON object), decodes each with the loads it is given (orjson's, protocol's
 * codec), checks a command's fields, hands them to on_command, and writes the ack it
 * returns as protocol.encode_local_ack does (its payload {"re", "ts", "body"}, in that
 * order: the coordinator routes an ack by its leading "re"). A command's cost on this
 * 2-core VM is mostly its code run cold after the idle between commands; machine code
 * here is shared by every agent process (one mapped .so), the Python it replaces was
 * private to each (docs/performance.md, "The ninth session's cut").
 *
 * The descriptor is the caller's to own: serve() neither closes nor shuts it. Hand it a
 * dup() of the socket's, so that a close() of the socket from another thread (after its
 * shutdown(), which ends the recv() here) cannot leave this loop reading a number the
 * kernel has given to another file.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <errno.h>
#include <stdint.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>

static PyObject * str_id;
static PyObject * str_kind;
static PyObject * str_body;
static PyObject * str_ts;
static PyObject * str_to;
static PyObject * str_re;

#define READ_SIZE 65536

/* A frame's length prefix: 4 bytes, big-endian (protocol._LOCAL_LENGTH). */
static uint32_t frame_length(const char * head)
{
  const unsigned char * b = (const unsigned char *)head;
  return ((uint32_t)b[0] << 24) | ((uint32_t)b[1] << 16) | ((uint32_t)b[2] << 8) |
         (uint32_t)b[3];
}

typedef struct {
  char * data;
  size_t len;
  size_t cap;
} Buffer;

static int buffer_reserve(Buffer * b, size_t need)
{
  if (b->cap - b->len >= need) {
    return 0;
  }
  size_t cap = b->cap ? b->cap : READ_SIZE;
  while (cap - b->len < need) {
    cap *= 2;
  }
  char * data = PyMem_RawRealloc(b->data, cap);
  if (data == NULL) {
    PyErr_NoMemory();
    return -1;
  }
  b->data = data;
  b->cap = cap;
  return 0;
}

/* Write all of data (GIL released); 0, or -1 with errno. */
static int send_all(int fd, const char * data, size_t len)
{
  int rc = 0;
  Py_BEGIN_ALLOW_THREADS
  while (len > 0) {
    ssize_t n = send(fd, data, len, MSG_NOSIGNAL);
    if (n < 0) {
      if (errno == EINTR) {
        continue;
      }
      rc = -1;
      break;
    }
    data += n;
    len -= (size_t)n;
  }
  Py_END_ALLOW_THREADS
  return rc;
}

/* A command's fields, checked as LocalCommandClient._run_command checks them; 1 and the
 * new references in out[], 0 if malformed, -1 on an error. */
static int command_fields(PyObject * message, PyObject * out[5])
{
  PyObject * id = PyDict_GetItemWithError(message, str_id);
  PyObject * kind = id ? PyDict_GetItemWithError(message, str_kind) : NULL;
  PyObject * body = kind ? PyDict_GetItemWithError(message, str_body) : NULL;
  PyObject * ts = body ? PyDict_GetItemWithError(message, str_ts) : NULL;
  PyObject * to = ts ? PyDict_GetItemWithError(message, str_to) : NULL;
  if (PyErr_Occurred()) {
    return -1;
  }
  if (to == NULL || !PyUnicode_Check(id) || !PyUnicode_Check(kind) || !PyDict_Check(body) ||
      !(PyLong_Check(ts) || PyFloat_Check(ts)) || !PyList_Check(to)) {
    return 0;
  }
  double stamp = PyFloat_AsDouble(ts);
  if (stamp == -1.0 && PyErr_Occurred()) {
    return -1;
  }
  Py_ssize_t n = PyList_GET_SIZE(to);
  PyObject * names = PyTuple_New(n);
  if (names == NULL) {
    return -1;
  }
  for (Py_ssize_t i = 0; i < n; i++) {
    PyObject * name = PyObject_Str(PyList_GET_ITEM(to, i));  /* tuple(map(str, to)) */
    if (name == NULL) {
      Py_DECREF(names);
      return -1;
    }
    PyTuple_SET_ITEM(names, i, name);
  }
  PyObject * when = PyFloat_FromDouble(stamp);
  if (when == NULL) {
    Py_DECREF(names);
    return -1;
  }
  out[0] = Py_NewRef(id);
  out[1] = Py_NewRef(kind);
  out[2] = Py_NewRef(body);
  out[3] = when;
  out[4] = names;
  return 1;
}

/* The ack frame answering command re: 4-byte length, then dumps({"re", "ts", "body"}). */
static PyObject * ack_frame(PyObject * dumps, PyObject * re, PyObject * body)
{
  struct timespec now;
  clock_gettime(CLOCK_REALTIME, &now);
  PyObject * ack = PyDict_New();
  PyObject * ts = PyFloat_FromDouble((double)now.tv_sec + (double)now.tv_nsec * 1e-9);
  if (ack == NULL || ts == NULL || PyDict_SetItem(ack, str_re, re) < 0 ||
      PyDict_SetItem(ack, str_ts, ts) < 0 || PyDict_SetItem(ack, str_body, body) < 0) {
    Py_XDECREF(ack);
    Py_XDECREF(ts);
    return NULL;
  }
  Py_DECREF(ts);
  PyObject * payload = PyObject_CallOneArg(dumps, ack);
  Py_DECREF(ack);
  if (payload == NULL) {
    return NULL;
  }
  if (!PyBytes_Check(payload) || PyBytes_GET_SIZE(payload) > (Py_ssize_t)UINT32_MAX) {
    Py_DECREF(payload);
    PyErr_SetString(PyExc_TypeError, "dumps must return bytes of at most 4 GiB");
    return NULL;
  }
  Py_ssize_t size = PyBytes_GET_SIZE(payload);
  PyObject * frame = PyBytes_FromStringAndSize(NULL, size + 4);
  if (frame == NULL) {
    Py_DECREF(payload);
    return NULL;
  }
  unsigned char * out = (unsigned char *)PyBytes_AS_STRING(frame);
  out[0] = (unsigned char)((uint32_t)size >> 24);
  out[1] = (unsigned char)((uint32_t)size >> 16);
  out[2] = (unsigned char)((uint32_t)size >> 8);
  out[3] = (unsigned char)size;
  memcpy(out + 4, PyBytes_AS_STRING(payload), (size_t)size);
  Py_DECREF(payload);
  return frame;
}

/* One frame's payload: "" to go on, a reason (str) to end the connection ("\x01": end
 * it unreported, the ack's send failed), NULL on an error. */
static PyObject * run_frame(const char * data, size_t size, int fd, PyObject * loads,
                            PyObject * dumps, PyObject * on_command, PyObject * warn)
{
  PyObject * payload = PyBytes_FromStringAndSize(data, (Py_ssize_t)size);
  if (payload == NULL) {
    return NULL;
  }
  PyObject * message = PyObject_CallOneArg(loads, payload);
  Py_DECREF(payload);
  if (message == NULL) {
    if (!PyErr_ExceptionMatches(PyExc_ValueError)) {
      return NULL;
    }
    PyObject * type, * value, * trace;
    PyErr_Fetch(&type, &value, &trace);
    PyErr_NormalizeException(&type, &value, &trace);
    PyObject * reason = PyUnicode_FromFormat("malformed local frame: %S",
                                             value ? value : Py_None);
    Py_XDECREF(type);
    Py_XDECREF(value);
    Py_XDECREF(trace);
    return reason;
  }
  if (!PyDict_Check(message)) {
    Py_DECREF(message);
    return PyUnicode_FromString("malformed local frame: not an object");
  }
  PyObject * fields[5];
  int ok = command_fields(message, fields);
  Py_DECREF(message);
  if (ok < 0) {
    return NULL;
  }
  if (ok == 0) {
    PyObject * warned = PyObject_CallNoArgs(warn);
    if (warned == NULL) {
      return NULL;
    }
    Py_DECREF(warned);
    return PyUnicode_FromString("");
  }
  PyObject * answer = PyObject_Vectorcall(on_command, fields, 5, NULL);
  for (int i = 1; i < 5; i++) {
    Py_DECREF(fields[i]);
  }
  if (answer == NULL || answer == Py_None) {
    Py_DECREF(fields[0]);
    if (answer == NULL) {
      return NULL;
    }
    Py_DECREF(answer);
    return PyUnicode_FromString("");
  }
  PyObject * frame = ack_frame(dumps, fields[0], answer);
  Py_DECREF(fields[0]);
  Py_DECREF(answer);
  if (frame == NULL) {
    return NULL;
  }
  int sent = send_all(fd, PyBytes_AS_STRING(frame), (size_t)PyBytes_GET_SIZE(frame));
  Py_DECREF(frame);
  /* A failed send ends the connection quietly, as a failed recv does. */
  return PyUnicode_FromString(sent < 0 ? "\x01" : "");
}

static PyObject * local_io_serve(PyObject * module, PyObject * const * args, Py_ssize_t nargs)
{
  (void)module;
  if (nargs != 6) {
    PyErr_SetString(PyExc_TypeError,
                    "serve(fd, loads, dumps, on_command, warn, frame_max) takes 6 arguments");
    return NULL;
  }
  long fd_number = PyLong_AsLong(args[0]);
  long long frame_max = PyLong_AsLongLong(args[5]);
  if (PyErr_Occurred()) {
    return NULL;
  }
  int fd = (int)fd_number;
  if (fd_number < 0 || fd_number > INT32_MAX || frame_max < 0) {
    PyErr_SetString(PyExc_ValueError, "serve: a negative fd or frame_max");
    return NULL;
  }
  PyObject * loads = args[1];
  PyObject * dumps = args[2];
  PyObject * on_command = args[3];
  PyObject * warn = args[4];
  Buffer buffer = {NULL, 0, 0};
  PyObject * result = NULL;
  for (;;) {
    if (buffer_reserve(&buffer, READ_SIZE) < 0) {
      break;
    }
    ssize_t got;
    Py_BEGIN_ALLOW_THREADS
    do {
      got = recv(fd, buffer.data + buffer.len, buffer.cap - buffer.len, 0);
    } while (got < 0 && errno == EINTR);
    Py_END_ALLOW_THREADS
    if (got < 0) {  /* a reset or the like: ended, as at its end (the Python loop's too) */
      result = PyUnicode_FromString("");
      break;
    }
    if (got == 0) {
      result = PyUnicode_FromString(buffer.len ? "the local command socket closed within "
                                                 "a frame" : "");
      break;
    }
    buffer.len += (size_t)got;
    size_t start = 0;
    while (result == NULL && buffer.len - start >= 4) {
      uint32_t size = frame_length(buffer.data + start);
      if ((long long)size > frame_max) {
        result = PyUnicode_FromFormat("local frame of %lu bytes (at most %lld)",
                                      (unsigned long)size, frame_max);
        break;
      }
      if (buffer.len - start - 4 < size) {
        if (buffer_reserve(&buffer, 4 + (size_t)size - (buffer.len - start)) < 0) {
          goto out;
        }
        break;
      }
      PyObject * reason = run_frame(buffer.data + start + 4, size, fd, loads, dumps,
                                    on_command, warn);
      if (reason == NULL) {
        goto out;
      }
      start += 4 + (size_t)size;
      if (PyUnicode_GET_LENGTH(reason) > 0) {
        result = reason;
        if (PyUnicode_READ_CHAR(reason, 0) == 1) {  /* the send failed: end, unreported */
          Py_DECREF(reason);
          result = PyUnicode_FromString("");
          if (result == NULL) {
            goto out;
          }
        }
      } else {
        Py_DECREF(reason);
      }
    }
    if (result != NULL) {
      break;
    }
    memmove(buffer.data, buffer.data + start, buffer.len - start);
    buffer.len -= start;
  }
out:
  PyMem_RawFree(buffer.data);
  return result;
}

/* The "re" an ack's payload begins with (protocol.local_ack_reference's rule), or None. */
static PyObject * ack_reference(const char * payload, size_t size)
{
  static const char prefix[] = "{\"re\":\"";
  const size_t skip = sizeof(prefix) - 1;
  if (size < skip || memcmp(payload, prefix, skip) != 0) {
    Py_RETURN_NONE;
  }
  size_t window = size - skip < 64 ? size - skip : 64;
  const char * end = memchr(payload + skip, '"', window);
  if (end == NULL || end == payload + skip) {
    Py_RETURN_NONE;
  }
  for (const char * c = payload + skip; c < end; c++) {
    if ((unsigned char)*c >= 0x80) {
      Py_RETURN_NONE;
    }
  }
  return PyUnicode_DecodeASCII(payload + skip, end - (payload + skip), NULL);
}

/* Append (reference, payload) for each whole frame of data[0:len] to frames; how many
 * bytes they took, or -1 (an error set: a frame over frame_max is a ValueError). */
static Py_ssize_t cut_frames(const char * data, size_t len, long long frame_max,
                             PyObject * frames)
{
  size_t start = 0;
  while (len - start >= 4) {
    uint32_t size = frame_length(data + start);
    if ((long long)size > frame_max) {
      PyErr_Format(PyExc_ValueError, "local frame of %lu bytes (at most %lld)",
                   (unsigned long)size, frame_max);
      return -1;
    }
    if (len - start - 4 < size) {
      break;
    }
    const char * payload = data + start + 4;
    PyObject * reference = ack_reference(payload, size);
    PyObject * bytes = reference ? PyBytes_FromStringAndSize(payload, size) : NULL;
    PyObject * pair = bytes ? PyTuple_Pack(2, reference, bytes) : NULL;
    Py_XDECREF(reference);
    Py_XDECREF(bytes);
    if (pair == NULL || PyList_Append(frames, pair) < 0) {
      Py_XDECREF(pair);
      return -1;
    }
    Py_DECREF(pair);
    start += 4 + (size_t)size;
  }
  return (Py_ssize_t)start;
}

static PyObject * local_io_receive(PyObject * module, PyObject * const * args,
                                   Py_ssize_t nargs)
{
  (void)module;
  if (nargs != 3 || !PyByteArray_Check(args[1])) {
    PyErr_SetString(PyExc_TypeError, "receive(fd, pending: bytearray, frame_max)");
    return NULL;
  }
  long fd = PyLong_AsLong(args[0]);
  long long frame_max = PyLong_AsLongLong(args[2]);
  if (PyErr_Occurred()) {
    return NULL;
  }
  if (fd < 0 || fd > INT32_MAX || frame_max < 0) {
    PyErr_SetString(PyExc_ValueError, "receive: a negative fd or frame_max");
    return NULL;
  }
  PyObject * pending = args[1];
  char data[READ_SIZE];
  ssize_t got;
  do {
    got = recv((int)fd, data, sizeof data, MSG_DONTWAIT);
  } while (got < 0 && errno == EINTR);
  if (got < 0 && (errno == EAGAIN || errno == EWOULDBLOCK)) {
    return PyList_New(0);
  }
  if (got <= 0) {
    Py_RETURN_NONE;  /* its end, or a reset */
  }
  PyObject * frames = PyList_New(0);
  if (frames == NULL) {
    return NULL;
  }
  Py_ssize_t held = PyByteArray_GET_SIZE(pending);
  if (held == 0) {  /* the usual case: whole frames, read in place */
    Py_ssize_t used = cut_frames(data, (size_t)got, frame_max, frames);
    if (used < 0) {
      Py_DECREF(frames);
      return NULL;
    }
    if (used < got && PyByteArray_Resize(pending, got - used) == 0) {
      memcpy(PyByteArray_AS_STRING(pending), data + used, (size_t)(got - used));
    } else if (used < got) {
      Py_DECREF(frames);
      return NULL;
    }
    return frames;
  }
  if (PyByteArray_Resize(pending, held + got) < 0) {
    Py_DECREF(frames);
    return NULL;
  }
  char * buffer = PyByteArray_AS_STRING(pending);
  memcpy(buffer + held, data, (size_t)got);
  Py_ssize_t used = cut_frames(buffer, (size_t)(held + got), frame_max, frames);
  if (used < 0) {
    Py_DECREF(frames);
    return NULL;
  }
  Py_ssize_t left = held + got - used;
  memmove(buffer, buffer + used, (size_t)left);
  if (PyByteArray_Resize(pending, left) < 0) {
    Py_DECREF(frames);
    return NULL;
  }
  return frames;
}

static PyMethodDef module_methods[] = {
  {"receive", (PyCFunction)(void (*)(void))local_io_receive, METH_FASTCALL,
   "receive(fd, pending, frame_max) -> list | None: one non-blocking read of fd: each "
   "frame it completes (with the bytes kept in the bytearray pending) as (the ack's "
   "leading re or None, its payload); [] if nothing was there, None at the connection's "
   "end. ValueError for a frame over frame_max."},
  {"serve", (PyCFunction)(void (*)(void))local_io_serve, METH_FASTCALL,
   "serve(fd, loads, dumps, on_command, warn, frame_max) -> str: run the commands "
   "arriving on fd until its connection ends: '' at its end between frames or when it "
   "failed (as the Python loop, unreported), else why it must end. on_command(id, kind, body, ts, to) returns the ack's body (None: no ack); "
   "warn() is called for a malformed command (the connection goes on)."},
  {NULL, NULL, 0, NULL},
};

static struct PyModuleDef local_io_module = {
  PyModuleDef_HEAD_INIT,
  .m_name = "faultplane_agent._local_io",
  .m_doc = PyDoc_STR("The agent's end of the local command socket, in C."),
  .m_size = -1,
  .m_methods = module_methods,
};

PyMODINIT_FUNC PyInit__local_io(void)
{
  str_id = PyUnicode_InternFromString("id");
  str_kind = PyUnicode_InternFromString("kind");
  str_body = PyUnicode_InternFromString("body");
  str_ts = PyUnicode_InternFromString("ts");
  str_to = PyUnicode_InternFromString("to");
  str_re = PyUnicode_InternFromString("re");
  if (str_id == NULL || str_kind == NULL || str_body == NULL || str_ts == NULL ||
      str_to == NULL || str_re == NULL) {
    return NULL;
  }
  return PyModule_Create(&local_io_module);
}
