"""The GP classifiers' model file: one ``.npz``, no pickle.

A file holds the classifier's own arrays (the dense classifier's training
inputs, labels and EP sites; the sparse one's inducing inputs and m-sized
predictive vectors), ``metadata_json`` (a JSON object whose ``format`` names
the classifier and ``format_version`` its layout), and what the caller adds:
``extra_{name}`` arrays and the metadata's ``extra`` object
(:class:`blepos.engine.model.LosModel` keeps its decision surface, path loss
and engine parameters there).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["DENSE_FORMAT", "DENSE_FORMAT_VERSION", "SPARSE_FORMAT", "SPARSE_FORMAT_VERSION", "read_model_npz",
           "write_model_npz"]

DENSE_FORMAT = "blepos-gpc"
"""``format`` of a :class:`blepos.core.gpc.GPClassifier` file."""
DENSE_FORMAT_VERSION = 1
SPARSE_FORMAT = "blepos-gpc-sparse"
"""``format`` of a :class:`blepos.core.sparse_gpc.SparseGPClassifier` file."""
SPARSE_FORMAT_VERSION = 1


def write_model_npz(path, meta: dict, own: dict, extra_metadata: dict | None, arrays: dict | None) -> Path:
    """One model file: ``own`` arrays, ``extra_*`` arrays and the JSON metadata (no pickle)."""
    if extra_metadata:
        meta = {**meta, "extra": extra_metadata}
    payload = {**own, "metadata_json": np.array(json.dumps(meta, default=float))}
    for k, v in (arrays or {}).items():
        payload[f"extra_{k}"] = np.asarray(v)
    path = Path(path)
    with open(path, "wb") as fh:
        np.savez_compressed(fh, **payload)
    return path


def read_model_npz(path, fmt: str, what: str, own: tuple[str, ...],
                   max_version: int | None = None) -> tuple[dict, dict, dict]:
    """``(metadata, own arrays, extra arrays)`` of a file :func:`write_model_npz` wrote, the extra arrays
    by name without their ``extra_`` prefix. ValueError when its ``format`` is not ``fmt`` (``what``
    names the model in the message) or its ``format_version`` is above ``max_version`` (None: any)."""
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["metadata_json"]))
        if meta.get("format") != fmt:
            raise ValueError(f"{path}: not a blepos {what} model (format={meta.get('format')!r})")
        if max_version is not None and meta.get("format_version", 0) > max_version:
            raise ValueError(f"{path}: model format {meta['format_version']} is newer than supported")
        data = {k: z[k] for k in own}
        arrays = {k[6:]: z[k] for k in z.files if k.startswith("extra_")}
    return meta, data, arrays
