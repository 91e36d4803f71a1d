"""Telemetry ingest: parse JSON or CSV bodies, check plausibility row by row, store in bulk.

Malformed bodies (unparseable, a missing column, a wrong type, a timestamp without an
offset) are refused as a whole. Implausible rows are rejected one by one with a reason,
and the good rows are stored. Parsing avoids per-row pydantic models: a year of 5-minute
samples is 105 120 rows in one request.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from service.core.errors import FieldError, InvalidError
from service.core.timeutil import EARLIEST_TS, TimestampError, parse_aware
from service.core.units import INDOOR, OUTDOOR, TemperatureKind, celsius_problem, kilowatt_problem
from service.db.models import Building
from service.repo.telemetry import Sample, add_samples

NUMERIC = ("t_in_c", "t_out_c", "q_sol_wm2", "p_hp_kw", "p_bh_kw")
REQUIRED = ("ts", *NUMERIC)
# Physical plausibility of each channel: closed range (°C, °C, W/m², kW, kW). A heated
# room above 45 °C or outdoor air above 50 °C is not a reading but a mistake, most often
# °F sent as °C, which the rejection says (service.core.units).
TEMPERATURES: dict[str, TemperatureKind] = {"t_in_c": INDOOR, "t_out_c": OUTDOOR}
RANGES: dict[str, tuple[float, float]] = {
    "t_in_c": (INDOOR.low_c, INDOOR.high_c),
    "t_out_c": (OUTDOOR.low_c, OUTDOOR.high_c),
    "q_sol_wm2": (0.0, 1500.0),
    "p_hp_kw": (0.0, math.inf),
    "p_bh_kw": (0.0, math.inf),
}
_TRUE = {"1", "true", "yes"}
_FALSE = {"", "0", "false", "no"}


@dataclass
class Rejection:
    index: int
    field: str
    reason: str

    def as_dict(self) -> dict[str, Any]:
        return {"index": self.index, "field": self.field, "reason": self.reason}


@dataclass
class IngestReport:
    """Counts of one request; ``rejections`` lists each rejected row (conflicts included)."""

    accepted: int = 0
    duplicates: int = 0
    rejections: list[Rejection] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {
            "accepted": self.accepted,
            "duplicates": self.duplicates,
            "rejected": len(self.rejections),
            "rejections": [r.as_dict() for r in self.rejections[:MAX_LISTED_REJECTIONS]],
        }


#: Rejections listed in an answer at most (``rejected`` counts them all): the first ones.
MAX_LISTED_REJECTIONS = 1000


def _malformed(errors: list[FieldError]) -> InvalidError:
    return InvalidError(f"malformed telemetry body: {len(errors)} error(s)", errors)


#: What a number too large for a float (a 400-digit integer) is told.
TOO_LARGE = "must be a number of magnitude below 1.8e308"


def _number(value: Any) -> float | None:
    """``value`` as a float; None if it is not a number; inf if it is an integer too
    large for a float (the caller names it, as :data:`TOO_LARGE`)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    try:
        return float(value)
    except OverflowError:
        return math.inf


def parse_json(body: bytes) -> list[Sample]:
    """Samples of ``{"samples": [{"ts", "t_in_c", …, "defrost"?}, …]}``."""
    try:
        doc = json.loads(body)
    except (UnicodeDecodeError, ValueError) as exc:
        raise _malformed([FieldError("body", f"must be JSON: {exc}")]) from None
    items = doc.get("samples") if isinstance(doc, dict) else None
    if not isinstance(items, list):
        raise _malformed([FieldError("samples", "must be a list of sample objects")])
    out: list[Sample] = []
    errors: list[FieldError] = []
    for i, item in enumerate(items):
        if not isinstance(item, dict):
            errors.append(FieldError(f"samples[{i}]", "must be an object"))
            continue
        row_ok = True
        values: list[float] = []
        for name in NUMERIC:
            raw = item.get(name)
            number = _number(raw)
            if number is None:
                rule = "required" if name not in item else "must be a number"
                errors.append(FieldError(f"samples[{i}].{name}", rule))
                row_ok = False
            elif isinstance(raw, int) and math.isinf(number):
                errors.append(FieldError(f"samples[{i}].{name}", TOO_LARGE))
                row_ok = False
            else:
                values.append(number)
        raw_ts = item.get("ts")
        ts = 0
        try:
            if not isinstance(raw_ts, str):
                raise TimestampError("required" if raw_ts is None else "must be a string")
            ts = parse_aware(raw_ts)
        except TimestampError as exc:
            errors.append(FieldError(f"samples[{i}].ts", str(exc)))
            row_ok = False
        defrost = item.get("defrost", False)
        if defrost is None:
            defrost = False
        if not isinstance(defrost, bool):
            errors.append(FieldError(f"samples[{i}].defrost", "must be a boolean"))
            row_ok = False
        if row_ok:
            out.append((ts, values[0], values[1], values[2], values[3], values[4], defrost))
    if errors:
        raise _malformed(errors)
    return out


def parse_csv(body: bytes) -> list[Sample]:
    """Samples of CSV with a header row naming ``ts, t_in_c, …`` (and optional ``defrost``)."""
    try:
        return _parse_csv(body)
    except csv.Error as exc:  # e.g. a stray carriage return inside a field
        raise _malformed([FieldError("body", f"must be CSV: {exc}")]) from None


def _parse_csv(body: bytes) -> list[Sample]:
    try:
        text = body.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise _malformed([FieldError("body", "must be UTF-8 text")]) from None
    reader = csv.reader(io.StringIO(text))
    header = [h.strip() for h in next(reader, [])]
    missing = [c for c in REQUIRED if c not in header]
    if missing:
        raise _malformed([FieldError(f"header.{c}", "required column") for c in missing])
    pos = [header.index(c) for c in REQUIRED]
    defrost_pos = header.index("defrost") if "defrost" in header else None
    width = len(header)
    out: list[Sample] = []
    errors: list[FieldError] = []
    for i, row in enumerate(reader):
        if not row:
            continue
        if len(row) != width:
            errors.append(FieldError(f"samples[{i}]", f"must have {width} columns"))
            continue
        try:
            ts = parse_aware(row[pos[0]].strip())
        except TimestampError as exc:
            errors.append(FieldError(f"samples[{i}].ts", str(exc)))
            continue
        try:
            v = [float(row[p]) for p in pos[1:]]
        except ValueError:
            bad = next(n for n, p in zip(NUMERIC, pos[1:], strict=True) if not _is_float(row[p]))
            errors.append(FieldError(f"samples[{i}].{bad}", "must be a number"))
            continue
        huge = [n for n, p, x in zip(NUMERIC, pos[1:], v, strict=True)
                if math.isinf(x) and _overflows(row[p])]  # fmt: skip
        if huge:
            errors.append(FieldError(f"samples[{i}].{huge[0]}", TOO_LARGE))
            continue
        defrost = False
        if defrost_pos is not None:
            flag = row[defrost_pos].strip().lower()
            if flag not in _TRUE and flag not in _FALSE:
                errors.append(FieldError(f"samples[{i}].defrost", "must be true or false"))
                continue
            defrost = flag in _TRUE
        out.append((ts, v[0], v[1], v[2], v[3], v[4], defrost))
    if errors:
        raise _malformed(errors)
    return out


def _overflows(text: str) -> bool:
    """A finite number written out (``1e400``, 400 digits) that a float cannot hold, as
    opposed to ``inf`` (rejected per row as not finite)."""
    return "inf" not in text.lower()


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def check_plausible(
    samples: Sequence[Sample], *, p_hp_max_kw: float, p_bh_max_kw: float, latest_ts: int
) -> tuple[list[int], list[Rejection]]:
    """(indices of plausible samples, rejections of the others; the first failure per row).

    The checks run vectorised over all rows; only rejected rows are examined one by one to
    name their reason.
    """
    if not samples:
        return [], []
    limits = {"p_hp_kw": p_hp_max_kw, "p_bh_kw": p_bh_max_kw}
    arr = np.array([s[:6] for s in samples], dtype=np.float64)
    low = np.array([RANGES[n][0] for n in NUMERIC])
    high = np.array([min(RANGES[n][1], limits.get(n, math.inf)) for n in NUMERIC])
    values = arr[:, 1:6]
    with np.errstate(invalid="ignore"):
        ok = (arr[:, 0] >= EARLIEST_TS) & (arr[:, 0] <= latest_ts)
        ok &= ((values >= low) & (values <= high)).all(axis=1)
    ok &= np.isfinite(values).all(axis=1)
    rejected: list[Rejection] = []
    for i in np.flatnonzero(~ok).tolist():
        reason = _first_problem(samples[i], limits, latest_ts)
        assert reason is not None  # the vectorised check and the reasons agree
        rejected.append(Rejection(i, f"samples[{i}].{reason[0]}", reason[1]))
    return np.flatnonzero(ok).tolist(), rejected


def _first_problem(
    sample: Sample, limits: dict[str, float], latest_ts: int
) -> tuple[str, str] | None:
    if sample[0] > latest_ts:
        return "ts", "more than the allowed tolerance in the future"
    if sample[0] < EARLIEST_TS:
        return "ts", "before 1970-01-01: not a plausible sample time"
    for name, value in zip(NUMERIC, sample[1:6], strict=True):
        if not math.isfinite(value):
            return name, "must be finite"
        low, high = RANGES[name]
        kind = TEMPERATURES.get(name)
        if kind is not None and (problem := celsius_problem(value, kind)) is not None:
            return name, problem
        if not low <= value <= high:
            return name, f"must lie in [{low:g}, {high:g}]"
        limit = limits.get(name)
        if limit is not None and (problem := kilowatt_problem(value, limit)) is not None:
            return name, problem
    return None


def ingest(
    session: Session,
    *,
    building: Building,
    samples: Sequence[Sample],
    latest_ts: int,
    received_ts: int,
    min_coverage: float,
) -> IngestReport:
    """Check and store parsed samples; the caller commits."""
    good, rejections = check_plausible(
        samples, p_hp_max_kw=building.p_hp_max_kw, p_bh_max_kw=building.p_bh_max_kw,
        latest_ts=latest_ts,
    )  # fmt: skip
    candidates = [samples[i] for i in good]
    result = add_samples(
        session, building_id=building.id, samples=candidates, received_ts=received_ts,
        min_coverage=min_coverage,
    )  # fmt: skip
    rejections.extend(
        Rejection(good[j], f"samples[{good[j]}]", "conflict: differs from the stored sample")
        for j in result.conflicts
    )
    rejections.sort(key=lambda r: r.index)
    return IngestReport(len(result.accepted), len(result.duplicates), rejections)


def parse_body(body: bytes, media_type: str) -> list[Sample]:
    """Dispatch on the media type (``application/json`` or ``text/csv``)."""
    if media_type == "text/csv":
        return parse_csv(body)
    return parse_json(body)


def media_types() -> Iterable[str]:
    return ("application/json", "text/csv")
