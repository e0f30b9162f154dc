/* The loop's wait for its absolute deadline with the interpreter lock released (runtime/loop.py:
 * RealClock uses it where it is built, else its Python waits). A Python busy-wait holds the lock for
 * the whole wait, and the daemon's command and publisher threads then get it only at the
 * interpreter's switch interval (5 ms); here they run while the loop waits.
 *
 *   spin_until(deadline_s, grab_s)        poll CLOCK_MONOTONIC (no timer interrupt needed) with the
 *                                         lock released until grab_s before the deadline, take the
 *                                         lock back, poll the rest holding it: the wait for the lock
 *                                         falls before the deadline, not after it
 *   sleep_until(deadline_s)               one clock_nanosleep(TIMER_ABSTIME) with the lock released
 *   sleep_spin_until(deadline_s, spin_s, grab_s)   sleep until spin_s before, then spin_until
 *
 * A deadline already past returns at once, the lock kept (an overdue tick runs without a switch).
 * Times are CLOCK_MONOTONIC seconds, time.monotonic()'s clock on Linux.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <errno.h>
#include <time.h>

static double now_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static inline void relax(void)
{
#if defined(__x86_64__) || defined(__i386__)
    __asm__ __volatile__("pause");
#elif defined(__aarch64__)
    __asm__ __volatile__("yield");
#endif
}

static void sleep_abs(double deadline_s)
{
    struct timespec ts;
    double sec = (double)(long)deadline_s;
    ts.tv_sec = (time_t)sec;
    ts.tv_nsec = (long)((deadline_s - sec) * 1e9);
    if (ts.tv_nsec >= 1000000000L) {
        ts.tv_sec += 1;
        ts.tv_nsec -= 1000000000L;
    }
    while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR) {
    }
}

static void spin_to(double t_s)
{
    while (now_s() < t_s)
        relax();
}

static PyObject *w_spin_until(PyObject *self, PyObject *args)
{
    double deadline, grab;
    if (!PyArg_ParseTuple(args, "dd", &deadline, &grab))
        return NULL;
    double release_until = deadline - grab;
    if (now_s() < release_until) {
        Py_BEGIN_ALLOW_THREADS
        spin_to(release_until);
        Py_END_ALLOW_THREADS
    }
    spin_to(deadline);
    Py_RETURN_NONE;
}

static PyObject *w_sleep_until(PyObject *self, PyObject *args)
{
    double deadline;
    if (!PyArg_ParseTuple(args, "d", &deadline))
        return NULL;
    if (now_s() < deadline) {
        Py_BEGIN_ALLOW_THREADS
        sleep_abs(deadline);
        Py_END_ALLOW_THREADS
    }
    Py_RETURN_NONE;
}

static PyObject *w_sleep_spin_until(PyObject *self, PyObject *args)
{
    double deadline, spin, grab;
    if (!PyArg_ParseTuple(args, "ddd", &deadline, &spin, &grab))
        return NULL;
    double wake = deadline - spin, release_until = deadline - grab;
    if (now_s() < release_until) {
        Py_BEGIN_ALLOW_THREADS
        if (now_s() < wake)
            sleep_abs(wake);
        spin_to(release_until);
        Py_END_ALLOW_THREADS
    }
    spin_to(deadline);
    Py_RETURN_NONE;
}

static PyObject *w_monotonic(PyObject *self, PyObject *noargs) { return PyFloat_FromDouble(now_s()); }

static PyMethodDef methods[] = {
    {"spin_until", w_spin_until, METH_VARARGS, "spin_until(deadline_s, grab_s): poll to the deadline, the GIL released until grab_s before it"},
    {"sleep_until", w_sleep_until, METH_VARARGS, "sleep_until(deadline_s): clock_nanosleep(TIMER_ABSTIME), the GIL released"},
    {"sleep_spin_until", w_sleep_spin_until, METH_VARARGS, "sleep_spin_until(deadline_s, spin_s, grab_s): sleep to spin_s before, then spin_until"},
    {"monotonic", w_monotonic, METH_NOARGS, "CLOCK_MONOTONIC in seconds (the clock the waits use)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_wait", "The loop's deadline waits, GIL released.", -1, methods};

PyMODINIT_FUNC PyInit__wait(void) { return PyModule_Create(&module); }
