"""Strict JSON for every file training writes (``metrics.jsonl``, ``results.json``, ``curriculum.json``, ...).

Python's ``json`` writes NaN and infinity as bare ``NaN`` / ``Infinity`` tokens, which strict parsers
(RFC 8259: JavaScript, jq, most languages' libraries) reject. The rule here: every non-finite float
(Python or numpy, at any depth) is written as ``null``, numpy scalars as their Python value, and the
text is produced with ``allow_nan=False`` so nothing else slips through. A metrics entry also lists the
keys it nulled under ``"non_finite"`` (see :func:`entry`), so a null that stood for NaN (a diverged
loss, a mean over no episodes) is told apart from a missing value.
"""

from __future__ import annotations

import json
import math

import numpy as np


def sanitize(value, _path: str = "", _found: list | None = None):
    """``(clean, paths)``: ``value`` with non-finite floats replaced by ``None`` (numpy scalars and 0-d arrays
    made Python values, tuples made lists), and the dotted paths of what was replaced."""
    found = [] if _found is None else _found
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value.item()
    elif isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        if math.isfinite(value):
            return value, found
        found.append(_path or "value")
        return None, found
    if isinstance(value, dict):
        return {k: sanitize(v, f"{_path}.{k}" if _path else str(k), found)[0] for k, v in value.items()}, found
    if isinstance(value, (list, tuple)):
        return [sanitize(v, f"{_path}[{i}]", found)[0] for i, v in enumerate(value)], found
    return value, found


def dumps(value, **kwargs) -> str:
    """Strict JSON text of ``value`` after :func:`sanitize` (``kwargs`` go to :func:`json.dumps`)."""
    return json.dumps(sanitize(value)[0], allow_nan=False, **kwargs)


def entry(metrics: dict) -> dict:
    """A metrics-log entry: :func:`sanitize`\\ d, with ``"non_finite"`` listing the keys nulled (if any)."""
    clean, found = sanitize(metrics)
    if found:
        clean["non_finite"] = found
    return clean
