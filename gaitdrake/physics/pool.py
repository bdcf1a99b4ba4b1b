"""Worker processes for the physics bridge: a persistent pool, one `Engine` per process.

This module imports neither torch nor (at import time) pydrake: a worker process imports it
first and reports any failure to build its Engine (an import error included) to the parent.
A `WorkerPool` runs one gaitdrake.physics.engine.Engine per worker process (fresh interpreters talking
pickles over pipes) and is handed contiguous chunks of the batch; every batch element is
computed by exactly the same code whatever the chunking, so results are bit-identical for any
number of workers.
"""
from __future__ import annotations

import fcntl
import gc
import json
import os
import select
import signal
import subprocess
import sys
import time
import traceback
import weakref
from importlib import metadata
from multiprocessing.connection import Connection

from gaitdrake.errors import DivergenceError

# --------------------------------------------------------------------- worker processes
# Workers are fresh interpreters started with subprocess (not multiprocessing): "spawn" and
# "forkserver" re-import the parent's __main__, which breaks every script without an
# `if __name__ == "__main__":` guard. Messages are pickles over two pipes per worker.
_WORKER_CODE = ("import sys, json; sys.path[:0] = json.loads(sys.argv[1]); "
                "from gaitdrake.physics.pool import _serve; _serve(int(sys.argv[2]), int(sys.argv[3]))")


# AutoDiffXd allocates a derivative vector for nearly every scalar operation, so malloc and free
# are a large share of a step. Workers are fresh processes, so their allocator can be chosen at
# start (never a computed value changes: a test checks results are bit-identical); the costs
# are measured by benchmarks/step.py (allocator_cpu_saving_vs_glibc):
#   "mimalloc"     LD_PRELOAD of mimalloc (wheel cmeel-mimalloc), the fastest. Falls back to
#                  "glibc-tuned" when the library is not installed or the platform has no
#                  LD_PRELOAD. Freed memory is kept for reuse (MIMALLOC_PURGE_DELAY=-1, unless
#                  set): with mimalloc's default purge the implicit Jacobian's numpy temporaries
#                  page-fault back in whenever other work runs between two steps.
#   "glibc-tuned"  glibc with a deeper per-thread cache (MALLOC_TUNABLE; glibc keeps only 7 free
#                  blocks per size class by default), a few MB more per worker.
#   "glibc"        plain glibc: the environment without our MALLOC_TUNABLE or mimalloc.
# An in-process Physics uses whatever allocator its process was started with.
MALLOC_TUNABLE = "glibc.malloc.tcache_count=65535"
ALLOCATORS = ("mimalloc", "glibc-tuned", "glibc")


def check_allocator(allocator: str) -> str:
    """allocator, if it is one of ALLOCATORS; else ValueError naming the choices."""
    if allocator not in ALLOCATORS:
        raise ValueError(f"allocator must be one of {ALLOCATORS}, not {allocator!r}")
    return allocator


def mimalloc_library() -> str | None:
    """Path of libmimalloc.so from the cmeel-mimalloc wheel, or None when it is not installed."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        files = metadata.files("cmeel-mimalloc") or []
    except metadata.PackageNotFoundError:
        return None
    for f in files:
        if f.name == "libmimalloc.so" and os.path.exists(path := str(f.locate())):
            return path
    return None


def worker_environment(allocator: str = "mimalloc") -> tuple[dict, str]:
    """(environment, allocator actually used) for worker processes: ours plus the allocator's
    settings (see ALLOCATORS), and single-threaded BLAS/OpenMP (a worker is one core's worth of
    work, and idle BLAS threads spin)."""
    check_allocator(allocator)
    env = dict(os.environ)
    for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(name, "1")
    library = mimalloc_library()
    if allocator == "mimalloc" and library is None:
        allocator = "glibc-tuned"
    # Ours are added, or removed (the parent may run with them, e.g. benchmarks/step.py).
    preload = [p for p in env.get("LD_PRELOAD", "").split() if p != library]
    tunables = [t for t in env.get("GLIBC_TUNABLES", "").split(":") if t and t != MALLOC_TUNABLE]
    if allocator == "mimalloc":
        preload.insert(0, library)
        env.setdefault("MIMALLOC_PURGE_DELAY", "-1")
    if allocator == "glibc-tuned" and not any(t.startswith("glibc.malloc.tcache_count") for t in tunables):
        tunables.append(MALLOC_TUNABLE)
    for name, value in (("LD_PRELOAD", " ".join(preload)), ("GLIBC_TUNABLES", ":".join(tunables))):
        if value:
            env[name] = value
        else:
            env.pop(name, None)
    return env, allocator


# A reply (a chunk's Jacobians, ~150 KB for 8 elements) larger than the pipe (64 KB by default)
# would hold the worker in its write until the parent, still computing its own share, reads.
# A pipe as large as Linux allows unprivileged (1 MB) takes it in one write, and the worker is
# free as soon as it has pickled its reply.
PIPE_BYTES = 1 << 20


def _widen_pipe(fd: int) -> None:
    """Grow pipe fd's buffer to PIPE_BYTES where the platform allows it (else leave it)."""
    try:
        fcntl.fcntl(fd, getattr(fcntl, "F_SETPIPE_SZ", 1031), PIPE_BYTES)
    except (OSError, ValueError):  # not Linux, or over /proc/sys/fs/pipe-max-size
        pass


# Blocking in read() lets an idle core halt; under a hypervisor waking the halted vCPU, and
# computing on its cooled caches, slows the next step (benchmarks/step.py's "*_blocking"
# figures). So each side polls for its next message for up to SPIN_S before it blocks: between
# the steps of a rollout the worker waits well under 1 ms; in longer pauses (a backward pass,
# an optimizer step) it then blocks, after SPIN_S of spent CPU. Polling yields the core to any
# other runnable process.
SPIN_S = 0.005


def _poller(fd: int):
    """A poll object watching fd for input (made once per pipe, used by _poll_then_wait)."""
    poller = select.poll()
    poller.register(fd, select.POLLIN)
    return poller


def _poll_then_wait(poller, seconds: float) -> None:
    """Return once poller's pipe is readable (or closed) or `seconds` (s) have passed, polling
    without sleeping."""
    if seconds <= 0:
        return
    deadline = time.perf_counter() + seconds
    while not poller.poll(0) and time.perf_counter() < deadline:
        os.sched_yield()


def _serve(read_fd: int, write_fd: int):
    """Worker process main loop: build an Engine, then answer (method, args) until told to stop
    (None) or until the parent is gone (end of file on the pipe)."""
    # Ctrl-C reaches the whole process group: the parent handles it and shuts us down.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    inbox, outbox = Connection(read_fd, writable=False), Connection(write_fd, readable=False)
    try:
        # Imported here, not at module level: a failure (pydrake missing or broken) is then
        # reported to the parent like any other construction error.
        from gaitdrake.physics.engine import Engine

        engine_args, spin_s = inbox.recv()
        engine = Engine(*engine_args)
        gc.freeze()  # the plant and imports are permanent: keep them out of every collection
        outbox.send(("ready", os.getpid()))
    except BaseException as e:  # report construction failures instead of dying silently
        outbox.send(("error", type(e).__name__, f"{e}\n{traceback.format_exc()}"))
        return
    poller = _poller(read_fd)
    while True:
        try:
            _poll_then_wait(poller, spin_s)
            msg = inbox.recv()
        except (EOFError, OSError):  # parent gone
            return
        if msg is None:
            return
        method, args = msg
        try:
            start = time.perf_counter()
            result = getattr(engine, method)(*args)
            reply = ("ok", result, time.perf_counter() - start)
        except DivergenceError as e:
            reply = ("error", "DivergenceError", str(e))
        except Exception as e:
            reply = ("error", type(e).__name__, f"{e}\n{traceback.format_exc()}")
        try:
            outbox.send(reply)
        except (OSError, ValueError):  # parent gone
            return


def _shutdown(owner_pid: int, procs, links, in_flight, graceful: bool = True):
    """Stop the workers: ask politely (graceful) or terminate at once (a worker may be busy
    or blocked writing a reply nobody will read, as when requests are still in flight), then
    make sure every process is reaped. In a forked child (e.g. a DataLoader worker) the pool
    is a copy: leave the workers alone."""
    if os.getpid() != owner_pid:
        return
    graceful = graceful and not any(in_flight)
    if graceful:
        for send, *_ in links:
            try:
                send.send(None)
            except (OSError, ValueError):
                pass
    for p in procs:
        if graceful:
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pass
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    for send, recv, *_ in links:
        send.close()
        recv.close()
    procs.clear()
    links.clear()


class WorkerPool:
    """`n` persistent worker processes, each with its own Engine (built once), started with
    `allocator` (see ALLOCATORS; `self.allocator` is the one in use after any fallback).

    `map(method, chunks)` sends one argument tuple per worker and gathers the results in order;
    `send(i, method, args)` and `receive(i)` keep several requests in flight on worker i
    (gaitdrake.physics.pipeline), `in_flight[i]` counting them (map() needs them all received).
    Shut down by close(), garbage collection, interpreter exit, or any exception (including
    KeyboardInterrupt) raised while waiting for workers; a worker also exits by itself when
    its parent disappears.
    """

    def __init__(self, n: int, engine_args: tuple, allocator: str = "mimalloc",
                 spin_s: float = SPIN_S):
        if not spin_s >= 0:
            raise ValueError(f"spin_s must be >= 0 (s), got {spin_s}")
        self.spin_s = float(spin_s)
        self._procs, self._links = [], []
        # Runs on close(), on garbage collection and at interpreter exit, whichever is first.
        self._owner_pid = os.getpid()
        self.in_flight = [0] * n  # requests sent with send() whose replies are not read yet
        self._finalizer = weakref.finalize(self, _shutdown, self._owner_pid, self._procs,
                                           self._links, self.in_flight)
        paths = json.dumps([p for p in sys.path if p])
        env, self.allocator = worker_environment(allocator)
        for _ in range(n):
            to_child_r, to_child_w = os.pipe()
            from_child_r, from_child_w = os.pipe()
            _widen_pipe(from_child_w)
            try:
                p = subprocess.Popen([sys.executable, "-c", _WORKER_CODE, paths,
                                      str(to_child_r), str(from_child_w)],
                                     pass_fds=(to_child_r, from_child_w), stdin=subprocess.DEVNULL,
                                     env=env)
            finally:
                os.close(to_child_r)
                os.close(from_child_w)
            self._procs.append(p)
            # (to the worker, from the worker, a poller of the latter)
            self._links.append((Connection(to_child_w, readable=False),
                                Connection(from_child_r, writable=False), _poller(from_child_r)))
            self._links[-1][0].send((engine_args, self.spin_s))
        self.pids = [self._recv(link)[1] for link in self._links]

    @property
    def size(self) -> int:
        return len(self._links)

    # ------------------------------------------------------------ one worker at a time
    def send(self, i: int, method: str, args: tuple) -> None:
        """Ask worker i for engine.method(*args) without waiting; the replies come back in
        order through receive(i). Several requests may be in flight."""
        self.check_usable()
        try:
            self._links[i][0].send((method, args))
        except OSError:  # its reading end is closed: the worker is gone
            self.close(graceful=False)
            raise RuntimeError("a physics worker process died unexpectedly") from None
        self.in_flight[i] += 1

    def ready(self, i: int) -> bool:
        """Whether worker i's next reply can be read without waiting."""
        self.check_usable()
        return bool(self._links[i][2].poll(0))

    def receive(self, i: int):
        """The result of the oldest request sent to worker i with send(), waiting for it.
        A DivergenceError in the worker is raised here and leaves the pool usable; any other
        failure, or an interrupt while waiting, closes the pool."""
        return self._receive(i)[0]

    def _receive(self, i: int):
        """receive(i) and the worker's compute time (s) for it."""
        self.check_usable()
        if self.in_flight[i] <= 0:
            raise RuntimeError(f"no request of worker {i} is in flight")
        self.in_flight[i] -= 1
        try:
            _, result, compute_s = self._recv(self._links[i])
            return result, compute_s
        except DivergenceError:
            raise
        except BaseException:
            self.close(graceful=False)
            raise

    def check_usable(self):
        """Raise RuntimeError if the pool is closed or belongs to another process."""
        if not self._links:
            raise RuntimeError("the physics worker pool is closed")
        if os.getpid() != self._owner_pid:
            raise RuntimeError("this Physics's workers belong to the process that created it; "
                               "create a Physics in the forked process instead")

    def _recv(self, link):
        try:
            _poll_then_wait(link[2], self.spin_s)
            msg = link[1].recv()
        except (EOFError, OSError):
            self.close(graceful=False)
            raise RuntimeError("a physics worker process died unexpectedly") from None
        if msg[0] == "error":
            if msg[1] == "DivergenceError":
                raise DivergenceError(msg[2])
            self.close(graceful=False)
            raise RuntimeError(f"physics worker failed: {msg[1]}: {msg[2]}")
        return msg

    def map(self, method: str, chunks: list[tuple], local=None) -> list:
        """Run engine.method(*chunk) on worker i for chunks[i]; results in order.

        local: a callable run in this process while the workers compute; its result comes
        first. self.seconds then holds the compute time (s) of local and of each worker.
        A DivergenceError (here or in a worker) is raised after every reply has been drained,
        so the pool stays usable; so is any other exception of `local`."""
        self.check_usable()
        if any(self.in_flight):
            raise RuntimeError("map() with replies of send() still unread: receive them first")
        first_error = None
        try:
            for i, args in enumerate(chunks):
                self.send(i, method, args)
            results, seconds = [], []
            if local is not None:
                start = time.perf_counter()
                try:
                    results.append(local())
                except Exception as e:  # reported once the workers' replies are drained
                    first_error = e
                seconds.append(time.perf_counter() - start)
            for i in range(len(chunks)):
                try:  # drain every reply so the pipes stay in step after an error
                    result, compute_s = self._receive(i)
                    results.append(result)
                    seconds.append(compute_s)
                except DivergenceError as e:
                    first_error = first_error or e
            if first_error is not None:
                raise first_error
            self.seconds = seconds
            return results
        except DivergenceError:
            raise
        except BaseException as e:  # KeyboardInterrupt, broken pipe...: replies are out of step
            if e is not first_error:
                self.close(graceful=False)
            raise

    def close(self, graceful: bool = True):
        """Stop and reap the workers (idempotent)."""
        if self._finalizer.alive:
            _, _, (owner, procs, links, in_flight), _ = self._finalizer.detach()
            _shutdown(owner, procs, links, in_flight, graceful)
