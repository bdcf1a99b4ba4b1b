"""Pure-Python validation of a C3D file's header and parameter section, run before ezc3d opens it.

ezc3d (C++) trusts the file: a negative dimension count, an empty POINT:USED or a frame count that
wraps around make it index past its vectors and the process dies with SIGSEGV, which no Python
`except` can catch. `check_c3d` walks the same structure ezc3d walks, in the same order, and raises
a one-line DataError (file and field named) for anything ezc3d could not survive or that the
reader (gaitdrake.io.c3d) could not use. It reads the 512-byte header and the parameter blocks
only (at most 255 x 512 bytes), never the data section.

Layout (C3D User Guide, "The C3D file format"): the file is 512-byte blocks. Block 1 is the
header: byte 1 the parameter section's first block, byte 2 the key 0x50, then 16-bit words: 2
number of points, 3 analog samples per frame (all channels), 4/5 first/last frame (1-based), 7-8
the point scale (float; < 0: float data), 9 the data section's first block, 10 analog samples per
channel per frame, 11-12 the point rate (float). The parameter section starts with 4 bytes
(reserved, 0x50, number of blocks, processor type 83 + {1 Intel, 2 DEC, 3 MIPS}) followed by
records: int8 name length (< 0: locked; 0: end), int8 group id (< 0: a group, > 0: a parameter of
group |id|), the name, uint16 offset from that word to the next record (0: last), then for a
parameter int8 type (-1 char, 1 byte, 2 int16, 4 float), int8 number of dimensions (0..7), one
uint8 per dimension, the values (column-major), and for both an int8 description length and the
description.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path

from gaitdrake.errors import DataError

BLOCK = 512
KEY = 0x50
PROCESSORS = {84: "Intel", 85: "DEC", 86: "MIPS"}
TYPES = {-1: "char", 1: "byte", 2: "int16", 4: "float"}
MAX_DIMENSIONS = 7  # the C3D User Guide's limit on a parameter's dimensions
MAX_ANALOG_RATIO = 65535  # analog samples per point frame: a 16-bit header word
MAX_RATE_HZ = 1e6  # no motion-capture or analog system samples faster
MAX_HEADER_FRAMES = 65535  # beyond, a frame count must be backed by the data it announces

# Parameters ezc3d or gaitdrake.io.c3d read a first value of: present means at least one value.
SCALARS = {("POINT", "USED"), ("POINT", "FRAMES"), ("POINT", "RATE"), ("POINT", "SCALE"),
           ("POINT", "DATA_START"), ("ANALOG", "USED"), ("ANALOG", "RATE"),
           ("ANALOG", "GEN_SCALE"), ("FORCE_PLATFORM", "USED"), ("EVENT", "USED"),
           ("ROTATION", "USED"), ("ROTATION", "DATA_START"), ("ROTATION", "RATE")}
# Parameters the reader uses as numbers or as text: the other kind is a damaged file.
NUMERIC = {"POINT": ("USED", "FRAMES", "RATE", "SCALE", "DATA_START"),
           "ANALOG": ("USED", "RATE", "SCALE", "OFFSET", "GEN_SCALE"),
           "FORCE_PLATFORM": ("USED", "TYPE", "CHANNEL", "CORNERS", "ORIGIN", "CAL_MATRIX", "ZERO"),
           "EVENT": ("USED", "TIMES"), "TRIAL": ("ACTUAL_START_FIELD", "ACTUAL_END_FIELD"),
           "ROTATION": ("USED", "DATA_START", "RATE", "RATIO")}
TEXT = {"POINT": ("UNITS", "LABELS", "ANGLES", "FORCES", "MOMENTS", "POWERS", "SCALARS",
                  "REACTIONS"),
        "ANALOG": ("UNITS", "LABELS"), "EVENT": ("CONTEXTS", "LABELS"), "SUBJECTS": ("NAMES",)}
INTEGER = {("POINT", "USED"), ("POINT", "DATA_START"), ("ANALOG", "USED"), ("ANALOG", "OFFSET"),
           ("FORCE_PLATFORM", "USED"), ("EVENT", "USED"), ("ROTATION", "USED"),
           ("ROTATION", "DATA_START")}


@dataclass(frozen=True)
class Parameter:
    """One parameter record: type (-1/1/2/4), dims (as in the file), values (numbers, or the raw
    bytes for char), at: byte offset of the record in the file."""

    group: str
    name: str
    type: int
    dims: tuple[int, ...]
    values: tuple
    at: int

    @property
    def count(self) -> int:
        """Number of values (for char: of strings, the first dimension being their length)."""
        n = math.prod(self.dims) if self.dims else 1
        if self.type == -1:
            return n // self.dims[0] if self.dims and self.dims[0] else 0
        return n

    def first(self) -> float:
        return float(self.values[0])


@dataclass(frozen=True)
class Header:
    """The header words that size the data (0-based frames as ezc3d keeps them)."""

    param_block: int
    processor: int
    points: int
    analog_samples: int
    first_frame: int
    last_frame: int
    scale: float
    data_block: int
    analog_ratio: int
    rate: float
    frame_words: tuple[int, int] = (0, 0)  # header words 4-5 as written (first, last; 1-based)


def check_c3d(path: str | Path) -> dict[tuple[str, str], Parameter]:
    """Validate `path`'s header and parameter section; -> {(GROUP, NAME): Parameter}
    (see `check_c3d_header`)."""
    return check_c3d_header(path)[1]


def check_c3d_header(path: str | Path) -> tuple[Header, dict[tuple[str, str], Parameter]]:
    """Validate `path`'s header and parameter section; -> (Header, {(GROUP, NAME): Parameter}).

    Raises DataError naming the file and the field for: a file shorter than its header or
    parameter section, a wrong key byte or processor type, a malformed parameter record (name,
    group id, type, dimensions, value bytes, description, next-record pointer outside the section
    or not where the record ends), a parameter ezc3d reads that is empty or of the wrong kind, a
    non-finite or out-of-range rate, a frame count that wraps, and a data section that cannot hold
    one frame."""
    path = Path(path)
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            head = fh.read(BLOCK)
            header = _header(path, head, fh, size)
            fh.seek((header.param_block - 1) * BLOCK)
            section = fh.read(255 * BLOCK)
    except OSError as e:
        raise DataError(f"{path}: cannot read the file ({e.strerror or e})") from None
    params = _parameters(path, section, header)
    _check_kinds(path, params)
    _check_sizes(path, header, params, size)
    return header, params


def _bad(path: Path, what: str) -> DataError:
    return DataError(f"{path}: not a readable C3D file: {what}")


def _header(path: Path, head: bytes, fh, size: int) -> Header:
    """The header block `head` (and the processor byte, read through fh) -> Header."""
    if len(head) < BLOCK:
        raise _bad(path, f"{size} bytes, shorter than the 512-byte header")
    if head[1] != KEY:
        raise _bad(path, f"header byte 2 is 0x{head[1]:02X}, not the C3D key 0x50")
    if head[0] < 2:
        raise _bad(path, f"header: the parameter section starts at block {head[0]} (must be 2 "
                         "or later: block 1 is the header)")
    if (head[0] - 1) * BLOCK + 4 > size:
        raise _bad(path, f"header: the parameter section (block {head[0]}) is beyond the end "
                         f"of the file ({size} bytes)")
    fh.seek((head[0] - 1) * BLOCK)
    proc = fh.read(4)[3]
    if proc not in PROCESSORS:
        raise _bad(path, f"parameter section: processor type {proc} is not 84 (Intel), 85 "
                         "(DEC) or 86 (MIPS)")
    if proc == 86:
        raise _bad(path, "parameter section: MIPS (big-endian) files are not supported by the "
                         "C3D library")
    e = ">" if proc == 86 else "<"
    words = struct.unpack(e + "256H", head)
    first, last = words[3], words[4]
    first0 = first - 1 if first else 0  # ezc3d: 1-based unless the writer put 0
    last0 = last - 1 if last and first else last
    return Header(param_block=head[0], processor=proc, points=words[1], analog_samples=words[2],
                  first_frame=first0, last_frame=last0, scale=_float(head[12:16], proc),
                  data_block=words[8], analog_ratio=words[9], rate=_float(head[20:24], proc),
                  frame_words=(first, last))


def _float(b: bytes, proc: int) -> float:
    """A 4-byte float as ezc3d decodes it (DEC: swapped words, exponent - 1)."""
    if proc == 85:
        b = bytes([b[2], b[3], b[0], b[1] - 1 if b[1] else 0])
    return struct.unpack(">f" if proc == 86 else "<f", b)[0]


def _parameters(path: Path, sec: bytes, header: Header) -> dict[tuple[str, str], Parameter]:
    """Walk the records as ezc3d does; -> {(GROUP, NAME): Parameter} (group names upper-case)."""
    nblocks = sec[2]
    if nblocks == 0:
        raise _bad(path, "parameter section: the block count is 0")
    end = min(len(sec), nblocks * BLOCK)
    if len(sec) < nblocks * BLOCK:
        raise _bad(path, f"parameter section announces {nblocks} blocks but the file ends "
                         f"{len(sec)} bytes into it")
    base = (header.param_block - 1) * BLOCK
    groups: dict[int, str] = {}
    records: list[tuple[int, str, Parameter | None]] = []
    pos = 4
    while True:
        if pos + 2 > end:
            raise _bad(path, f"parameter section: record at byte {base + pos} runs past the "
                             f"section's end (byte {base + end})")
        nchar, gid = struct.unpack_from("bb", sec, pos)
        if nchar == 0:
            break
        rec, nxt = _record(path, sec, pos, end, base, header.processor)
        if gid == 0:
            raise _bad(path, f"parameter {rec[0]!r} at byte {base + pos}: group id 0")
        if gid < 0:
            groups[-gid] = rec[0].upper()
        records.append((gid, rec[0], rec[1]))
        if nxt == 0:
            break
        pos = nxt
    return _assemble(path, groups, records)


def _record(path: Path, sec: bytes, pos: int, end: int, base: int, proc: int):
    """One record at `pos` -> ((name, Parameter or None for a group), next record position or 0)."""
    nchar, gid = struct.unpack_from("bb", sec, pos)
    at = base + pos
    q = pos + 2 + abs(nchar)
    if q + 2 > end:
        raise _bad(path, f"parameter record at byte {at}: name runs past the section")
    name = sec[pos + 2:q].decode("latin-1").strip()
    e = ">" if proc == 86 else "<"
    (offset,) = struct.unpack_from(e + "H", sec, q)
    nxt = q + offset if offset else 0
    what = f"{'group' if gid < 0 else 'parameter'} {name!r} (byte {at})"
    q += 2
    param = None
    if gid > 0:
        param, q = _values(path, what, sec, q, end, proc, at)
    if q + 1 > end:
        raise _bad(path, f"{what}: description runs past the parameter section")
    ndesc = struct.unpack_from("b", sec, q)[0]
    if ndesc < 0:
        raise _bad(path, f"{what}: description length {ndesc} is negative")
    q += 1 + ndesc
    if q > end:
        raise _bad(path, f"{what}: description runs past the parameter section")
    if nxt and nxt != q:
        raise _bad(path, f"{what}: the pointer to the next record ({base + nxt}) is not where "
                         f"the record ends ({base + q})")
    return (name, param), nxt


def _values(path: Path, what: str, sec: bytes, q: int, end: int, proc: int, at: int):
    """A parameter's type, dimensions and values at q -> (Parameter, position after); the
    Parameter's group and name are filled in by _assemble."""
    if q + 2 > end:
        raise _bad(path, f"{what}: type and dimensions run past the parameter section")
    ptype, ndim = struct.unpack_from("bb", sec, q)
    if ptype not in TYPES:
        raise _bad(path, f"{what}: data type {ptype} is not -1 (char), 1 (byte), 2 (int16) "
                         "or 4 (float)")
    if not 0 <= ndim <= MAX_DIMENSIONS:
        raise _bad(path, f"{what}: {ndim} dimensions (a C3D parameter has 0 to {MAX_DIMENSIONS})")
    if ndim == 0 and ptype == -1:
        raise _bad(path, f"{what}: a char parameter without dimensions")
    q += 2
    if q + ndim > end:
        raise _bad(path, f"{what}: dimensions run past the parameter section")
    dims = tuple(sec[q:q + ndim])
    q += ndim
    nbytes = abs(ptype) * (math.prod(dims) if dims else 1)
    if q + nbytes > end:
        raise _bad(path, f"{what}: {TYPES[ptype]} {list(dims) or 'scalar'} needs {nbytes} "
                         "bytes, past the end of the parameter section")
    raw = sec[q:q + nbytes]
    if ptype == -1:
        values: tuple = (raw,)
    elif ptype == 4:
        values = tuple(_float(raw[i:i + 4], proc) for i in range(0, nbytes, 4))
    else:
        e = ">" if proc == 86 else "<"
        values = struct.unpack(e + ("b" if ptype == 1 else "h") * (nbytes // abs(ptype)), raw)
    return Parameter(group="", name="", type=ptype, dims=dims, values=values, at=at), q + nbytes


def _assemble(path: Path, groups: dict[int, str], records) -> dict[tuple[str, str], Parameter]:
    out: dict[tuple[str, str], Parameter] = {}
    for gid, name, p in records:
        if p is None:
            continue
        if gid not in groups:
            raise _bad(path, f"parameter {name!r} (byte {p.at}) belongs to group id {gid}, "
                             "which the file does not define")
        g, n = groups[gid], name.upper()
        out[(g, n)] = Parameter(group=g, name=n, type=p.type, dims=p.dims, values=p.values,
                                at=p.at)
    return out


def _check_kinds(path: Path, params: dict[tuple[str, str], Parameter]) -> None:
    """Empty scalars ezc3d indexes, and numbers stored as text or text stored as numbers."""
    for (g, n), p in params.items():
        field = f"parameter {g}:{n}"
        numeric = n in NUMERIC.get(g, ()) or (g == "ANALOG" and n.startswith(("SCALE", "OFFSET")))
        text = n in TEXT.get(g, ()) or (g in ("POINT", "ANALOG") and n.startswith("LABELS"))
        if numeric and p.type == -1:
            raise _bad(path, f"{field} is text; it must be numeric")
        if text and p.type != -1:
            raise _bad(path, f"{field} is {TYPES[p.type]}; it must be text (char)")
        if (g, n) in SCALARS and p.count == 0:
            raise _bad(path, f"{field} is empty (dimensions {list(p.dims)}); it must hold a value")
        if (g, n) in INTEGER and p.type == 4:
            raise _bad(path, f"{field} is float; it must be an integer (int16)")
        if p.type == 4 and numeric and not all(math.isfinite(v) for v in p.values):
            raise _bad(path, f"{field} holds a non-finite value")


def _check_sizes(path: Path, h: Header, params: dict[tuple[str, str], Parameter], size: int):
    """The counts, rates and frame range ezc3d sizes its arrays with: finite, in range, and a data
    section that holds at least one frame (a shorter file is reported by the reader, which knows
    how many frames it got)."""
    def get(g, n, default):
        p = params.get((g, n))
        return p.first() if p is not None and p.count else default

    points = int(get("POINT", "USED", h.points))
    channels = int(get("ANALOG", "USED", 0))
    if points < 0 or channels < 0:
        raise _bad(path, f"parameter {'POINT' if points < 0 else 'ANALOG'}:USED is "
                         f"{min(points, channels)} (a count cannot be negative)")
    prate = get("POINT", "RATE", h.rate)
    arate = get("ANALOG", "RATE", 0.0)
    for what, r in (("POINT:RATE", prate), ("ANALOG:RATE", arate), ("header point rate", h.rate)):
        if not (math.isfinite(r) and 0 <= r <= MAX_RATE_HZ):
            raise _bad(path, f"{what} is {r:g} Hz (must be in [0, {MAX_RATE_HZ:g}])")
    ratio = int(arate / prate) if prate >= 1 else h.analog_ratio
    if ratio > MAX_ANALOG_RATIO:
        raise _bad(path, f"ANALOG:RATE {arate:g} Hz is {ratio} times POINT:RATE {prate:g} Hz "
                         f"(at most {MAX_ANALOG_RATIO})")
    for name in ("SCALE", "OFFSET"):  # ezc3d scales channel i by SCALE[i], OFFSET[i]
        listed = sum(p.count for (g, n), p in params.items() if g == "ANALOG"
                     and n.startswith(name) and (n == name or n[len(name):].isdigit()))
        if channels and listed < channels:
            raise _bad(path, f"parameter ANALOG:{name} lists {listed} values for ANALOG:USED = "
                             f"{channels} channels")
    frames = _frames(path, h, params, points, channels)
    if any(g == "ROTATION" for g, _ in params):
        _check_rotation(path, h, params, frames, size)
    word = 4 if h.scale < 0 else 2
    per_frame = word * (4 * points + channels * ratio)
    start = int(get("POINT", "DATA_START", h.data_block))
    for what, block in (("POINT:DATA_START", start), ("header data block", h.data_block)):
        _check_start(path, what, block, h, size)
    have = size - (start - 1) * BLOCK
    if frames and per_frame and per_frame > have:
        raise _bad(path, f"data: one frame of {points} points and {channels} analog channels "
                         f"x {ratio} needs {per_frame} bytes; the file holds {have} after block "
                         f"{start}: it is truncated or its counts are damaged")
    if frames > MAX_HEADER_FRAMES and frames * per_frame > have:
        raise _bad(path, f"parameter POINT:FRAMES announces {frames} frames; the file holds "
                         f"{have // per_frame if per_frame else 0}")


def _check_start(path: Path, what: str, block: float, h: Header, size: int) -> None:
    """A data section's first block: after the parameter section, and inside the file."""
    if block <= h.param_block:
        raise _bad(path, f"{what} {block:g} is not a block after the parameter section (block "
                         f"{h.param_block})")
    if (block - 1) * BLOCK > size:
        raise _bad(path, f"{what} {block:g} is beyond the end of the file ({size} bytes): the "
                         "file is truncated")


def _frames(path: Path, h: Header, params, points: int, channels: int) -> int:
    """The frame count ezc3d will use: POINT:FRAMES when non-zero, else the header's range."""
    p = params.get(("POINT", "FRAMES"))
    if p is not None and p.count:
        n = int(p.first())
        if p.type != 4 and n < 0:
            n &= 0xFFFF  # an int16 holding 32768..65535 frames
        if n < 0:
            raise _bad(path, f"parameter POINT:FRAMES is {n} (cannot be negative)")
        if n:
            return n
    if points == 0 and channels == 0 and ("ROTATION", "USED") not in params:
        return 0
    if h.last_frame < h.first_frame:
        raise _bad(path, f"header: last frame {h.last_frame + 1} is before first frame "
                         f"{h.first_frame + 1}")
    return h.last_frame - h.first_frame + 1


def _check_rotation(path: Path, h: Header, params, frames: int, size: int) -> None:
    """The ROTATION group (ezc3d's rotations extension): gaitdrake does not use rotations, but
    ezc3d reads them, from ROTATION:DATA_START, USED matrices of 4 x 4 floats per sample and
    RATIO (or RATE / POINT:RATE) samples per frame."""
    def value(name):
        p = params.get(("ROTATION", name))
        return p.first() if p is not None and p.count else None

    used, start = value("USED"), value("DATA_START")
    if used is None or start is None:
        raise _bad(path, f"the ROTATION group lacks {'USED' if used is None else 'DATA_START'}")
    p = params.get(("POINT", "RATE"))
    prate = p.first() if p is not None and p.count else h.rate
    ratio = value("RATIO")
    if ratio is None:
        rate = value("RATE")
        ratio = rate / prate if rate is not None and prate and prate > 0 else 1.0
    if frames == 0 or not (math.isfinite(ratio) and 0 <= ratio <= MAX_ANALOG_RATIO) or used < 0:
        raise _bad(path, f"ROTATION group with {used:g} rotations x {ratio:g} per frame for "
                         f"{frames} frames")
    if used == 0:
        return  # ezc3d writes an empty ROTATION group; there is nothing to read
    _check_start(path, "ROTATION:DATA_START", start, h, size)
    if used * int(ratio) * 16 * 4 > size - (int(start) - 1) * BLOCK:
        raise _bad(path, f"ROTATION data of one frame ({used:g} x {int(ratio)} matrices) does "
                         f"not fit in the file after block {start:g}")
