"""Marker protocols: which file labels are the model's (Plug-in-Gait) markers.

A protocol table (gaitdrake/resources/*_mapping.toml, format in pig_mapping.toml) maps each model
marker to file labels, the first alternative with data winning; an alternative may be the
midpoint of two labels. Built in: Plug-in-Gait (lower and full body, SACR or LPSI/RPSI),
ISB/CAST anatomical landmarks and OpenSim gait2392. `recognise` picks the built-in protocol that
maps the most measured markers of a recording; a user table (`--mapping FILE.toml`) overrides.

Plug-in-Gait's SACR (and gait2392's V.Sacral) is the PSIS midpoint. The model has no sacral
marker, so without LPSI/RPSI in the file the two are derived: SACR -/+ half the PSIS separation
along the ASIS line, the separation being the model's PSIS/ASIS ratio times the measured
inter-ASIS distance (frames lacking any of SACR, LASI, RASI stay masked). The pelvis then has the
four markers the body layer's IK expects, and `data inspect` lists them as derived.
"""
from __future__ import annotations

import functools
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from gaitdrake import resources
from gaitdrake.errors import DataError
from gaitdrake.io.c3d import strip_prefix
from gaitdrake.io.markers import MARKERS
from gaitdrake.io.tomlfile import read_toml

BUILTIN_TABLES = ("pig_mapping.toml", "isb_mapping.toml", "gait2392_mapping.toml")
_MIDPOINT = re.compile(r"^\s*midpoint\(\s*([^,()]+?)\s*,\s*([^,()]+?)\s*\)\s*$", re.IGNORECASE)
_SEPARATORS = re.compile(r"[\s_.\-]+")


def normalise(label: str) -> str:
    """The key file labels are matched by: subject prefix dropped, upper case, no separators
    ('Sub:L_IAS' and 'l.ias' -> 'LIAS')."""
    return _SEPARATORS.sub("", strip_prefix(label)).upper()


@dataclass(frozen=True)
class Protocol:
    """A marker table: markers {model marker: (alternative, ...)} where an alternative is a file
    label or "midpoint(A, B)"; sacrum: labels from which LPSI/RPSI are derived when absent;
    psis_ratio: the model's PSIS separation / ASIS separation; placement {model marker: how the
    model uses the file's landmark}; notes about the protocol as a whole."""

    name: str
    title: str
    markers: dict
    sacrum: tuple[str, ...] = ()
    psis_ratio: float = 0.354
    placement: dict = field(default_factory=dict)
    notes: tuple[str, ...] = ()
    source: str = ""


def _alternatives(key: str, val, source: str) -> tuple[str, ...]:
    alts = [val] if isinstance(val, str) else list(val) if isinstance(val, (list, tuple)) else None
    if not alts or not all(isinstance(a, str) and a.strip() for a in alts):
        raise DataError(f"{source}: {key} must map to a file label or a list of labels, not {val!r}")
    for a in alts:
        if "(" in a and not _MIDPOINT.match(a):
            raise DataError(f"{source}: {key}: {a!r} is not a label or midpoint(A, B)")
    return tuple(a.strip() for a in alts)


def parse_table(table: dict, source: str, name: str = "custom") -> Protocol:
    """A protocol from a parsed TOML table (with [markers]) or a flat {model marker: label(s)}."""
    markers = table.get("markers", table) if isinstance(table.get("markers"), dict) else table
    out = {}
    for key, val in markers.items():
        if key not in MARKERS:
            raise DataError(f"{source}: {key!r} is not a model marker (known: {' '.join(MARKERS)})")
        out[key] = _alternatives(key, val, source)
    if not out:
        raise DataError(f"{source}: the mapping is empty")
    head = table.get("protocol", {}) if "markers" in table else {}
    derive = table.get("derive", {}) if "markers" in table else {}
    sacrum = derive.get("sacrum", ())
    sacrum = (sacrum,) if isinstance(sacrum, str) else tuple(sacrum)
    ratio = derive.get("psis_separation_per_asis", 0.354)
    if not isinstance(ratio, (int, float)) or not 0.0 < ratio < 1.0:
        raise DataError(f"{source}: [derive] psis_separation_per_asis must be in (0, 1), not {ratio!r}")
    placement = {k: str(v) for k, v in (table.get("placement", {}) if "markers" in table else {}).items()}
    bad = [k for k in placement if k not in MARKERS]
    if bad:
        raise DataError(f"{source}: [placement] {bad[0]!r} is not a model marker")
    return Protocol(name=str(head.get("name", name)), title=str(head.get("title", name)),
                    markers=out, sacrum=sacrum, psis_ratio=float(ratio), placement=placement,
                    notes=tuple(head.get("notes", ())), source=source)


def load_protocol(mapping: dict | str | Path, name: str = "custom") -> Protocol:
    """A protocol from a dict or a TOML file (the format of gaitdrake/resources/pig_mapping.toml;
    a flat table {model marker = "label"} is accepted too)."""
    if not isinstance(mapping, (str, Path)):
        return parse_table(dict(mapping), "mapping", name)
    p = Path(mapping)
    return parse_table(read_toml(p, "mapping file"), str(p), name)


@functools.cache
def builtin_protocols() -> tuple[Protocol, ...]:
    """The shipped protocol tables, Plug-in-Gait first (it wins ties)."""
    return tuple(load_protocol(resources.path(n), n.split("_")[0]) for n in BUILTIN_TABLES)


@dataclass(frozen=True)
class MarkerSelection:
    """A protocol applied to a recording: names [M] model markers, p [T, M, 3] (m, lab axes, NaN
    where unmeasured), sources {model marker: the file label(s) or derivation used}, derived
    (model markers computed from others), unused (file marker labels the model does not use),
    notes (duplicates, empty channels, derivations), approximate (model markers taken from a
    landmark near, not at, the Plug-in-Gait place; the table's [placement] says how far)."""

    protocol: Protocol
    names: tuple[str, ...]
    p: np.ndarray
    sources: dict
    derived: tuple[str, ...]
    unused: tuple[str, ...]
    notes: tuple[str, ...]
    approximate: tuple[str, ...] = ()

    @property
    def measured(self) -> int:
        """Model markers with at least one valid frame."""
        return int(np.isfinite(self.p).all(axis=2).any(axis=0).sum()) if self.p.size else 0


class _Columns:
    """File marker columns by normalised label; a label on several channels resolves once."""

    def __init__(self, labels: Sequence[str], kinds, p_LM: np.ndarray, source: str):
        self.labels, self.p, self.source = list(labels), p_LM, source
        self.counts = np.isfinite(p_LM).all(axis=2).sum(axis=0)
        self.by: dict[str, list[int]] = {}
        for j, (lab, kind) in enumerate(zip(labels, kinds)):
            if kind is None:
                self.by.setdefault(normalise(lab), []).append(j)
        self.chosen: dict[str, int] = {}
        self.dropped: set[int] = set()
        self.notes: list[str] = []

    def column(self, label: str) -> int | None:
        key = normalise(label)
        if key not in self.chosen:
            cols = self.by.get(key)
            if not cols:
                return None
            self.chosen[key] = cols[0] if len(cols) == 1 else self._pick(cols)
        return self.chosen[key]

    def _pick(self, cols: list[int]) -> int:
        """One of several channels with the same label: the one with data; if several have data
        and their labels differ (two subjects' prefixes), refuse."""
        with_data = [c for c in cols if self.counts[c] > 0]
        shown = ", ".join(f"{self.labels[c]} (channel {c + 1}, {self.counts[c]} frames)" for c in cols)
        if len(with_data) > 1 and len({self.labels[c].strip().upper() for c in with_data}) > 1:
            raise DataError(f"{self.source}: marker {strip_prefix(self.labels[cols[0]])} matches "
                            f"{len(cols)} channels with data ({shown}); keep one subject per file "
                            "or give an explicit mapping")
        keep = max(with_data, key=lambda c: self.counts[c]) if with_data else cols[0]
        self.dropped.update(c for c in cols if c != keep)
        self.notes.append(f"duplicate label {strip_prefix(self.labels[keep])}: {shown}; kept "
                          f"channel {keep + 1} (the one with the most data)")
        return keep

    def data(self, alt: str) -> tuple[np.ndarray, list[int], str] | None:
        """An alternative's [T, 3] data (NaN where unmeasured), its columns and a description."""
        m = _MIDPOINT.match(alt)
        if m is None:
            c = self.column(alt)
            return None if c is None else (self.p[:, c], [c], self.labels[c])
        ca, cb = self.column(m.group(1)), self.column(m.group(2))
        if ca is None or cb is None:
            return None
        mid = 0.5 * (self.p[:, ca] + self.p[:, cb])  # NaN unless both are measured
        return mid, [ca, cb], f"midpoint({self.labels[ca]}, {self.labels[cb]})"


def _resolve(cols: _Columns, protocol: Protocol):
    """-> ({model marker: (data [T, 3], columns, description)}, {model marker: index of the
    alternative used}): the first alternative with data, else the first present one (kept,
    fully masked)."""
    out, used = {}, {}
    for model, alts in protocol.markers.items():
        first = None
        for i, alt in enumerate(alts):
            got = cols.data(alt)
            if got is None:
                continue
            if first is None:
                first, used[model] = got, i
            if np.isfinite(got[0]).all(axis=1).any():
                first, used[model] = got, i
                break
        if first is not None:
            out[model] = first
    return out, used


def _approximate(protocol: Protocol, used: dict) -> list[str]:
    """Model markers taken from a landmark that is not the Plug-in-Gait place: a fallback
    alternative, a midpoint, or an entry the table's placement calls nearest."""
    out = []
    for m, i in used.items():
        note = protocol.placement.get(m, "")
        if note and (i > 0 or _MIDPOINT.match(protocol.markers[m][i]) or note.startswith("nearest")):
            out.append(m)
    return out


def _derive_psis(cols: _Columns, protocol: Protocol, found: dict, notes: list[str]) -> list[str]:
    """Add LPSI/RPSI derived from a sacral marker to `found` where the file has none with data."""
    def measured(m):
        return m in found and np.isfinite(found[m][0]).all(axis=1).any()

    todo = [m for m in ("LPSI", "RPSI") if not measured(m)]
    if not todo or not protocol.sacrum or not (measured("LASI") and measured("RASI")):
        return []
    sac = next((g for g in (cols.data(a) for a in protocol.sacrum) if g is not None), None)
    if sac is None:
        return []
    half = 0.5 * protocol.psis_ratio * (found["LASI"][0] - found["RASI"][0])
    for m in todo:
        how = f"derived from {sac[2]} (PSIS midpoint) {'+' if m == 'LPSI' else '-'} " \
              f"{0.5 * protocol.psis_ratio:.3f} x (LASI - RASI)"
        found[m] = (sac[0] + half if m == "LPSI" else sac[0] - half, sac[1], how)
    notes.append(f"{' and '.join(todo)} derived from {sac[2]} (the PSIS midpoint) and the ASIS "
                 f"line: the model's PSIS separation is {protocol.psis_ratio:g} x the inter-ASIS "
                 "distance")
    return todo


def select_markers(labels: Sequence[str], kinds: Sequence[str | None], p_LM: np.ndarray,
                   protocol: Protocol, source: str) -> MarkerSelection:
    """Apply `protocol` to a recording's marker channels (kinds None), p_LM [T, N, 3] (m)."""
    cols = _Columns(labels, kinds, p_LM, source)
    found, used_alt = _resolve(cols, protocol)
    notes: list[str] = []
    derived = _derive_psis(cols, protocol, found, notes)
    order = sorted(found, key=lambda m: (min(found[m][1]), MARKERS.index(m)))
    used = {c for m in order for c in found[m][1]} | cols.dropped
    markers = [j for j, k in enumerate(kinds) if k is None]
    unused = [labels[j] for j in markers if j not in used]
    empty = [labels[j] for j in markers if j not in used and cols.counts[j] == 0]
    if empty:
        notes.append(f"empty marker channel(s) (no valid frame), ignored: {' '.join(empty)}")
    p = np.stack([found[m][0] for m in order], axis=1) if order else np.empty((p_LM.shape[0], 0, 3))
    approx = [m for m in order if m in _approximate(protocol, used_alt)]
    return MarkerSelection(protocol=protocol, names=tuple(order), p=p,
                           sources={m: found[m][2] for m in order}, derived=tuple(derived),
                           unused=tuple(unused), notes=tuple(cols.notes + notes),
                           approximate=tuple(approx))


def file_markers(labels: Sequence[str], kinds: Sequence[str | None], limit: int = 40) -> str:
    """The recording's marker labels (kinds None) for an error message: the first `limit`."""
    markers = [lab for lab, k in zip(labels, kinds) if k is None]
    return f"{' '.join(markers[:limit]) or '(none)'}{' ...' if len(markers) > limit else ''}"


def recognise(labels: Sequence[str], kinds: Sequence[str | None], p_LM: np.ndarray,
              source: str) -> MarkerSelection:
    """The built-in protocol mapping the most measured model markers (then the most present
    ones; Plug-in-Gait first on ties). DataError when no protocol maps any marker."""
    best = None
    for proto in builtin_protocols():
        sel = select_markers(labels, kinds, p_LM, proto, source)
        score = (sel.measured, len(sel.names))
        if best is None or score > best[0]:
            best = (score, sel)
    if best[0] == (0, 0):
        names = ", ".join(p.title for p in builtin_protocols())
        raise DataError(f"{source}: no marker maps to the model's markers ({' '.join(MARKERS)}) "
                        f"in any known protocol ({names}); file markers: "
                        f"{file_markers(labels, kinds)}; give a TOML mapping file (--mapping)")
    return best[1]
