"""Fuzz the readers and the config loader with damaged input; count the outcomes.

Run: nice -n 10 python benchmarks/fuzz.py [--files 1000] [--configs 200] [--seed 0] [--unprotected]
     [--json OUT]

Inputs are mutated copies of the shared real recordings (../shared/data/real, or
$GAITDRAKE_REAL_DATA), of gaitdrake's own writers' output (write_c3d / write_trc of a synthetic
trial) and of the shipped demo config. C3D mutations: random bytes in the header and parameter
section, random bytes in the data, truncations, zeroed 4 kB blocks, a parameter's data type or a
dimension byte replaced, a record's next-record pointer replaced, a parameter's name changed (as
if it were missing). TRC mutations: random bytes,
truncations, zeroed blocks, a number field replaced by text/NaN/inf/huge values, a header value
replaced, a line dropped or duplicated. Config mutations: a value replaced by one of the wrong
type or out of range, a key dropped or misspelt, garbage bytes, truncations, flipped bytes.

Each input runs in a child process of this one (os.fork: the libraries are imported once) that
calls what the CLI calls: gaitdrake.data.inspect.inspect(path) and json.dumps of the result for a
recording (`gaitdrake data inspect FILE --json`), gaitdrake.vae.config.load(path) for a config
(what `gaitdrake train --config` runs before training). Outcomes:
  ok           loaded (the CLI would exit 0)
  clean_error  a GaitdrakeError of one line naming the input (exit 2, one stderr line)
  bare_error   ValueError/FileNotFoundError/... : the CLI prints it as one line with exit 2, but
               the message comes from Python, not from gaitdrake (may not name the file)
  multiline    a GaitdrakeError whose message spans lines (more than one stderr line)
  traceback    any other exception (the CLI would print a traceback)
  signal       the child died from a signal (a crash in native code)
  timeout      the child took longer than --timeout seconds
The report prints counts per outcome and per mutation, the first examples of every outcome other
than ok/clean_error, and the time per input of the C3D check (gaitdrake.io.c3d_check) against
that of parsing the same file in a child process instead (fork + ezc3d in the child + returning
the arrays), the alternative protection. With --unprotected, every C3D mutant also goes through
ezc3d alone (in a child): how many would have crashed the process without the pre-check, and
how many the pre-check rejects that ezc3d reads (files that are damaged but parse).
"""
from __future__ import annotations

import argparse
import json
import os
import pickle
import random
import re
import resource
import select
import signal
import sys
import tempfile
import time
import traceback
import warnings
from collections import Counter, defaultdict
from pathlib import Path

import ezc3d
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gaitdrake import resources  # noqa: E402
from gaitdrake.data.inspect import inspect  # noqa: E402
from gaitdrake.errors import GaitdrakeError  # noqa: E402
from gaitdrake.io.c3d import write_c3d  # noqa: E402
from gaitdrake.io.c3d_check import check_c3d  # noqa: E402
from gaitdrake.io.markers import MARKERS  # noqa: E402
from gaitdrake.io.records import ForcePlates, GaitEvent, Trial  # noqa: E402
from gaitdrake.io.trc import write_trc  # noqa: E402
from gaitdrake.vae import config as run_config  # noqa: E402

REAL_DATA = Path(os.environ.get("GAITDRAKE_REAL_DATA",
                                Path(__file__).resolve().parents[2] / "shared" / "data" / "real"))
OUTCOMES = ("ok", "clean_error", "bare_error", "multiline", "traceback", "signal", "timeout")
CLI_ERRORS = (FileNotFoundError, IsADirectoryError, PermissionError, ValueError)  # cli.main
CRASH_CASE = ("PiG_Motion-FlatFoot-Full.c3d", 10530, 0xFC)  # issue 27: SIGSEGV in ezc3d


# ----------------------------------------------------------------------------- seed inputs


def synthetic_trial(frames: int = 150, rate: float = 100.0, plates: bool = True) -> Trial:
    """A walking-like Trial (model frame, m): the model's markers at fixed body offsets moving
    forward at 1.2 m/s with a 1 Hz sway, heels and toes lifting in turn; a few gaps, four events,
    and two force plates at 10x the frame rate when `plates`."""
    t = np.arange(frames) / rate
    rng = np.random.default_rng(0)
    base = rng.uniform([-0.15, -0.2, 0.05], [0.15, 0.2, 1.5], size=(len(MARKERS), 3))
    p = np.repeat(base[None], frames, axis=0)
    p[..., 0] += 1.2 * t[:, None]
    p[..., 1] += 0.02 * np.sin(2 * np.pi * t)[:, None]
    for i, m in enumerate(MARKERS):
        if m.endswith(("HEE", "TOE", "ANK")):
            phase = 0.0 if m.startswith("L") else np.pi
            p[:, i, 2] = 0.05 + 0.08 * np.clip(np.sin(2 * np.pi * t + phase), 0, None)
    mask = np.ones((frames, len(MARKERS)), bool)
    mask[40:45, 3] = False
    p[~mask] = np.nan
    events = (GaitEvent("l", "foot_strike", 0.25), GaitEvent("r", "foot_off", 0.3),
              GaitEvent("r", "foot_strike", 0.75), GaitEvent("l", "foot_off", 0.8))
    fp = None
    if plates:
        ta = frames * 10
        ts = np.arange(ta) / (rate * 10)
        grf = np.zeros((2, ta, 3))
        grf[:, :, 2] = 700.0 * np.clip(np.sin(np.pi * (ts[None] - [[0.2], [0.7]]) / 0.6), 0, None)
        cop = np.stack([np.column_stack([0.3 + ts, np.full(ta, y), np.zeros(ta)])
                        for y in (0.1, -0.1)])
        cop[grf[..., 2] < 20.0] = np.nan
        fp = ForcePlates(grf=grf, cop=cop, free_moment=np.zeros((2, ta)), rate_hz=rate * 10)
    return Trial(marker_names=MARKERS, p_WM=p, mask=mask, rate_hz=rate, events=events,
                 force_plates=fp, height_m=1.7, mass_kg=70.0, subject="Synth", source="synthetic")


def seed_files(workdir: Path) -> dict[str, dict[str, bytes]]:
    """{"c3d": {name: bytes}, "trc": {name: bytes}}: the real recordings found in REAL_DATA and
    the writers' output for the synthetic trial (C3D in mm with plates and in m without; TRC)."""
    out: dict[str, dict[str, bytes]] = {"c3d": {}, "trc": {}}
    for f in sorted(REAL_DATA.glob("*")):
        if f.suffix.lower() in (".c3d", ".trc"):
            out[f.suffix.lower()[1:]][f.name] = f.read_bytes()
    trial = synthetic_trial()
    made = (write_c3d(workdir / "writer_mm.c3d", trial, subject_prefix="Synth"),
            write_c3d(workdir / "writer_m.c3d", synthetic_trial(plates=False), units="m"),
            write_trc(workdir / "writer_mm.trc", trial))
    for f in made:
        out[f.suffix[1:]][f.name] = f.read_bytes()
    return out


# ----------------------------------------------------------------------------- C3D mutations


def _param_records(data: bytes) -> list[tuple[int, int]]:
    """(file offset of the record, of its type byte) per parameter ([] when the walk fails)."""
    tmp = Path(tempfile.mkstemp(suffix=".c3d")[1])
    try:
        tmp.write_bytes(data)
        params = check_c3d(tmp)
    except GaitdrakeError:
        return []
    finally:
        tmp.unlink()
    out = []
    for p in params.values():
        nchar = abs(int.from_bytes(data[p.at:p.at + 1], "little", signed=True))
        out.append((p.at, p.at + 2 + nchar + 2))
    return out


def c3d_mutation(data: bytes, rng: random.Random) -> tuple[str, bytes]:
    """One random damage of a C3D file -> (mutation name, damaged bytes)."""
    b = bytearray(data)
    head = (b[0] - 1) * 512 if b and b[0] >= 2 else 512
    param_end = min(max((head + 512 * b[head + 2]) if head + 2 < len(b) else 512, 512), len(b))
    kind = rng.choice(("header_params", "header_params", "data", "truncate", "zero_block",
                       "swap_type", "dims", "pointer", "rename"))
    if kind == "header_params":
        for _ in range(rng.randint(1, 4)):
            b[rng.randrange(param_end)] = rng.randrange(256)
    elif kind == "data":
        for _ in range(rng.randint(1, 16)):
            b[rng.randrange(param_end, len(b)) if len(b) > param_end else 0] = rng.randrange(256)
    elif kind == "truncate":
        cut = rng.randrange(len(b)) if rng.random() < 0.5 else rng.randrange(param_end)
        del b[cut:]
    elif kind == "zero_block":
        start = rng.randrange(0, len(b), 512)
        b[start:start + 4096] = bytes(len(b[start:start + 4096]))
    else:
        types = _param_records(bytes(b))
        if not types:
            return c3d_mutation(data, rng)
        start, at = rng.choice(types)
        if kind == "rename":  # as good as a missing parameter: ezc3d falls back to defaults
            b[start + 2 + rng.randrange(at - 4 - start - 2)] = ord(rng.choice("XQ_Z"))
        elif kind == "swap_type":
            b[at] = rng.choice((0xFF, 1, 2, 4)) if rng.random() < 0.9 else rng.randrange(256)
        elif kind == "dims":
            off = at + 1 + (rng.randrange(b[at + 1] + 1) if b[at + 1] < 8 else 0)
            b[off] = rng.choice((0, 1, 7, 8, 0x80, 0xFC, 0xFF, rng.randrange(256)))
        else:
            b[at - 2:at] = rng.randrange(65536).to_bytes(2, "little")  # the next-record pointer
    return kind, bytes(b)


# ----------------------------------------------------------------------------- TRC mutations

_TRC_VALUES = ("", "nan", "NaN", "inf", "-inf", "1e300", "-1e38", "abc", "0", "-0", "1e6",
               "\x00", "1,5", "  ", "12.3.4", "0x10")


def trc_mutation(data: bytes, rng: random.Random) -> tuple[str, bytes]:
    """One random damage of a TRC file -> (mutation name, damaged bytes)."""
    kind = rng.choice(("bytes", "truncate", "zero_block", "field", "field", "header", "lines"))
    if kind in ("bytes", "truncate", "zero_block"):
        b = bytearray(data)
        if kind == "bytes":
            for _ in range(rng.randint(1, 8)):
                b[rng.randrange(len(b))] = rng.randrange(256)
        elif kind == "truncate":
            del b[rng.randrange(len(b)):]
        else:
            s = rng.randrange(len(b))
            b[s:s + 4096] = bytes(len(b[s:s + 4096]))
        return kind, bytes(b)
    lines = data.decode("utf-8", errors="replace").split("\n")
    if kind == "field":
        for _ in range(rng.randint(1, 5)):
            i = rng.randrange(5, max(6, len(lines) - 1))
            cells = lines[i].split("\t")
            cells[rng.randrange(len(cells))] = rng.choice(_TRC_VALUES)
            lines[i] = "\t".join(cells)
    elif kind == "header":
        i = rng.choice((1, 2, 3, 4))
        cells = lines[i].split("\t")
        cells[rng.randrange(len(cells))] = rng.choice(_TRC_VALUES + ("-100", "1e9", "mm", "km"))
        lines[i] = "\t".join(cells)
    else:
        i = rng.randrange(len(lines))
        if rng.random() < 0.5:
            del lines[i]
        else:
            lines.insert(i, lines[rng.randrange(len(lines))])
    return kind, "\n".join(lines).encode("utf-8", errors="replace")


# ----------------------------------------------------------------------------- config mutations

_WRONG = ('"fast"', "true", "[1, 2]", "{a = 1}", "-1", "0", "-0.5", "1e30", "nan", "inf", "-inf",
          "999999999999", '""', "3.5", "[]", '"synth"', "1979-05-27")


def config_mutation(text: str, rng: random.Random) -> tuple[str, bytes]:
    """One random damage of a TOML run config -> (mutation name, damaged bytes)."""
    lines = text.split("\n")
    keyed = [i for i, ln in enumerate(lines) if re.match(r"\s*[A-Za-z_]+\s*=", ln)]
    kind = rng.choice(("value", "value", "value", "drop_key", "unknown_key", "garbage",
                       "truncate", "bytes"))
    if kind == "value":
        for _ in range(rng.randint(1, 2)):
            i = rng.choice(keyed)
            key = lines[i].split("=", 1)[0]
            lines[i] = f"{key}= {rng.choice(_WRONG)}"
    elif kind == "drop_key":
        del lines[rng.choice(keyed)]
    elif kind == "unknown_key":
        i = rng.choice(keyed)
        lines[i] = re.sub(r"^(\s*)([A-Za-z_]+)", lambda m: m.group(1) + m.group(2) + "x", lines[i])
    elif kind == "garbage":
        b = bytearray(text.encode())
        pos = rng.randrange(len(b))
        b[pos:pos] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 32)))
        return kind, bytes(b)
    elif kind == "truncate":
        return kind, text.encode()[:rng.randrange(len(text))]
    else:
        b = bytearray(text.encode())
        for _ in range(rng.randint(1, 6)):
            b[rng.randrange(len(b))] = rng.randrange(256)
        return kind, bytes(b)
    return kind, "\n".join(lines).encode()


def demo_config_text() -> str:
    """The shipped demo config without comments (mutations then hit values, not comments)."""
    text = resources.path("configs/demo.toml").read_text()
    return "\n".join(ln.split("#", 1)[0].rstrip() for ln in text.split("\n")
                     if ln.split("#", 1)[0].strip())


# ----------------------------------------------------------------------------- isolation


def inspect_json(path: str) -> None:
    """What `gaitdrake data inspect PATH --json` computes."""
    json.dumps(inspect(path))


def load_config(path: str) -> None:
    """What `gaitdrake train --config PATH` runs before it trains."""
    run_config.load(path)


def _child(fn, arg, w: int) -> None:
    """In the forked child: run fn(arg) and write (outcome, detail) to fd w; never return."""
    try:
        os.dup2(os.open(os.devnull, os.O_WRONLY), 2)  # the C library's own messages
        soft, hard = resource.getrlimit(resource.RLIMIT_AS)
        resource.setrlimit(resource.RLIMIT_AS, (_address_space() + (4 << 30), hard))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                fn(arg)
                res = ("ok", "; ".join(sorted({str(c.message)[:100] for c in caught})))
            except GaitdrakeError as e:
                res = ("multiline" if "\n" in str(e).strip() else "clean_error", str(e))
            except CLI_ERRORS as e:
                res = ("bare_error", f"{type(e).__name__}: {e}")
            except BaseException as e:  # noqa: BLE001 - the point is to see every escape
                tb = traceback.extract_tb(e.__traceback__)[-1]
                where = f"{Path(tb.filename).name}:{tb.lineno}"
                res = ("traceback", f"{type(e).__name__}: {e} ({where})")
        os.write(w, pickle.dumps(res))
    finally:
        os._exit(0)


def _address_space() -> int:
    """This process's virtual size (bytes), the base for the child's memory limit."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    return 0


def run_isolated(fn, arg, timeout: float = 60.0) -> tuple[str, str]:
    """fn(arg) in a forked child -> (outcome, detail); see the module docstring for outcomes."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(r)
        _child(fn, arg, w)
    os.close(w)
    chunks, deadline = [], time.monotonic() + timeout
    while True:
        ready, _, _ = select.select([r], [], [], max(0.0, deadline - time.monotonic()))
        if not ready:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            os.close(r)
            return "timeout", f"> {timeout:g} s"
        chunk = os.read(r, 1 << 16)
        if not chunk:
            break
        chunks.append(chunk)
    os.close(r)
    _, status = os.waitpid(pid, 0)
    if os.WIFSIGNALED(status):
        return "signal", signal.Signals(os.WTERMSIG(status)).name
    if not chunks:
        return "signal", f"no result (exit status {status})"
    return pickle.loads(b"".join(chunks))


# ----------------------------------------------------------------------------- campaign


def file_mutants(seeds: dict[str, dict[str, bytes]], n: int, seed: int):
    """n mutated recordings, seeded: yields (label, suffix, bytes); the issue's crash case first."""
    rng = random.Random(seed)
    name, off, val = CRASH_CASE
    if name in seeds["c3d"]:
        b = bytearray(seeds["c3d"][name])
        b[off] = val
        yield f"{name}:crash_case_0xFC@10530", ".c3d", bytes(b)
        n -= 1
    pool = [(k, f, d) for k in ("c3d", "trc") for f, d in seeds[k].items()]
    for _ in range(n):
        kind, fname, data = rng.choice(pool)
        mut, b = (c3d_mutation if kind == "c3d" else trc_mutation)(data, rng)
        yield f"{fname}:{mut}", "." + kind, b


def config_mutants(n: int, seed: int):
    """n mutated run configs, seeded: yields (label, bytes); the issue's lr = "fast" first."""
    rng = random.Random(seed + 1)
    text = demo_config_text()
    yield "demo.toml:lr_fast", re.sub(r"(?m)^lr = .*$", 'lr = "fast"', text).encode()
    for _ in range(n - 1):
        mut, b = config_mutation(text, rng)
        yield f"demo.toml:{mut}", b


def raw_ezc3d(path: str) -> None:
    """ezc3d alone on a file, without gaitdrake's pre-check (what the reader did before it)."""
    c = ezc3d.c3d(path)
    c["data"]["points"], c["data"]["analogs"]


def unprotected_outcome(path: Path, timeout: float) -> str:
    """'passed/...' or 'rejected/...' (check_c3d's verdict) + what ezc3d alone does with the file:
    ok, exception (a Python exception: caught by the reader), signal or timeout."""
    try:
        check_c3d(path)
        verdict = "passed"
    except GaitdrakeError:
        verdict = "rejected"
    raw, _ = run_isolated(raw_ezc3d, str(path), timeout)
    return f"{verdict}/{raw if raw in ('ok', 'signal', 'timeout') else 'exception'}"


def campaign(files: int, configs: int, seed: int, timeout: float, workdir: Path,
             unprotected: bool = False) -> dict:
    """Run every mutant in isolation -> {"counts", "by_mutation", "examples", "seed_inputs",
    "unprotected"}; with `unprotected`, also every C3D mutant through ezc3d alone."""
    seeds = seed_files(workdir)
    counts = {"files": Counter(), "configs": Counter()}
    by_mut: dict[str, Counter] = defaultdict(Counter)
    examples: dict[str, list] = defaultdict(list)
    raw: Counter = Counter()
    jobs = [("files", lab, suf, b) for lab, suf, b in file_mutants(seeds, files, seed)]
    jobs += [("configs", lab, ".toml", b) for lab, b in config_mutants(configs, seed)]
    for i, (what, label, suffix, data) in enumerate(jobs):
        path = workdir / f"m{i:05d}{suffix}"
        path.write_bytes(data)
        outcome, detail = run_isolated(inspect_json if what == "files" else load_config,
                                       str(path), timeout)
        counts[what][outcome] += 1
        by_mut[label.rsplit(":", 1)[1]][outcome] += 1
        if unprotected and suffix == ".c3d":
            raw[unprotected_outcome(path, timeout)] += 1
        if outcome not in ("ok", "clean_error") and len(examples[outcome]) < 8:
            examples[outcome].append({"input": label, "kept_as": None, "detail": detail[:300]})
            keep = workdir.parent / f"fuzz_{outcome}_{i:05d}{suffix}"
            keep.write_bytes(data)
            examples[outcome][-1]["kept_as"] = str(keep)
        path.unlink()
    return {"counts": {k: dict(v) for k, v in counts.items()},
            "by_mutation": {k: dict(v) for k, v in sorted(by_mut.items())},
            "examples": dict(examples), "seed_inputs": {k: sorted(v) for k, v in seeds.items()},
            "unprotected": dict(sorted(raw.items()))}


def protection_cost(seeds: dict[str, dict[str, bytes]], workdir: Path, repeats: int = 20) -> dict:
    """Per-file time (ms, median over repeats) of check_c3d, of ezc3d in this process, and of
    ezc3d in a forked child that sends back the point and analog arrays."""
    def in_child(path):
        c = ezc3d.c3d(path)
        return pickle.dumps((c["data"]["points"], c["data"]["analogs"]))

    out = {}
    for name, data in seeds["c3d"].items():
        f = workdir / f"cost_{name}"
        f.write_bytes(data)
        row = {}
        for label, fn in (("check_c3d_ms", lambda: check_c3d(f)),
                          ("ezc3d_in_process_ms", lambda: ezc3d.c3d(str(f))),
                          ("ezc3d_in_child_ms", lambda: _fork_call(in_child, str(f)))):
            times = []
            for _ in range(repeats):
                t = time.perf_counter()
                fn()
                times.append(time.perf_counter() - t)
            row[label] = round(1e3 * float(np.median(times)), 3)
        row["bytes"] = len(data)
        out[name] = row
        f.unlink()
    return out


def _fork_call(fn, arg):
    """fn(arg) -> bytes computed in a forked child and read back through a pipe."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(r)
        try:
            os.write(w, fn(arg))
        finally:
            os._exit(0)
    os.close(w)
    chunks = []
    while chunk := os.read(r, 1 << 20):
        chunks.append(chunk)
    os.close(r)
    os.waitpid(pid, 0)
    return b"".join(chunks)


def report(res: dict) -> str:
    lines = []
    for what in ("files", "configs"):
        c = res["counts"][what]
        lines.append(f"{what}: {sum(c.values())} inputs: "
                     + ", ".join(f"{o} {c.get(o, 0)}" for o in OUTCOMES))
    lines.append("by mutation:")
    for mut, c in res["by_mutation"].items():
        lines.append(f"  {mut:16s} " + ", ".join(f"{o} {n}" for o, n in sorted(c.items())))
    for outcome, ex in res["examples"].items():
        lines.append(f"examples of {outcome}:")
        lines += [f"  {e['input']}: {e['detail']}  [{e['kept_as']}]" for e in ex]
    if res["unprotected"]:
        lines.append("C3D mutants: pre-check verdict / ezc3d alone on the same file: "
                     + ", ".join(f"{k} {n}" for k, n in res["unprotected"].items()))
    if res["cost"]:
        lines.append("protection cost per C3D file (ms, median):")
    for name, row in res["cost"].items():
        lines.append(f"  {name} ({row['bytes']} bytes): check_c3d {row['check_c3d_ms']:.2f}, "
                     f"ezc3d {row['ezc3d_in_process_ms']:.2f}, ezc3d in a child process "
                     f"{row['ezc3d_in_child_ms']:.2f}")
    lines.append(f"wall time {res['seconds']:.0f} s")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--files", type=int, default=1000, help="mutated C3D/TRC files")
    ap.add_argument("--configs", type=int, default=200, help="mutated TOML configs")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=60.0, help="seconds per input")
    ap.add_argument("--repeats", type=int, default=20,
                    help="timing repeats of the protection cost per file (0: not measured)")
    ap.add_argument("--unprotected", action="store_true",
                    help="also run ezc3d alone on every C3D mutant (what would crash unprotected)")
    ap.add_argument("--json", type=Path, help="write the result here")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="gaitdrake_fuzz_") as tmp:
        work = Path(tmp) / "inputs"
        work.mkdir()
        res = campaign(args.files, args.configs, args.seed, args.timeout, work, args.unprotected)
        res["cost"] = protection_cost(seed_files(work), work, args.repeats) if args.repeats else {}
        keep = Path(tempfile.gettempdir()) / "gaitdrake_fuzz_kept"
        keep.mkdir(exist_ok=True)
        for ex in res["examples"].values():
            for e in ex:
                e["kept_as"] = str(Path(e["kept_as"]).replace(keep / Path(e["kept_as"]).name))
    res["seconds"] = time.perf_counter() - t0
    res["args"] = {"files": args.files, "configs": args.configs, "seed": args.seed,
                   "timeout": args.timeout, "unprotected": args.unprotected}
    print(report(res))
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    bad = sum(res["counts"][w].get(o, 0) for w in res["counts"]
              for o in ("traceback", "signal", "timeout", "multiline"))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
