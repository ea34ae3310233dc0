"""Rewrite a run file into the schema-1 layout (labctl before issue 15): plain parameter
values in ``/entry/parameters/json`` and ``labctl_schema_version`` 1, as such files are on
disk, so the readers' compatibility is tested on the real layout."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from labctl.core.store.hdf5 import text_dataset


def to_schema_1(path: Path) -> None:
    """Turn run file ``path`` (written by this labctl) into a schema-1 file in place."""
    with h5py.File(path, "r+") as f:
        e = f["entry"]
        g = e["parameters"]
        stored = json.loads(g["json"].asstr()[()])
        plain = {k: v["value"] for k, v in stored.items()}
        del g["json"]
        text_dataset(g, "json", json.dumps(plain))
        for obj in (f, e):
            obj.attrs["labctl_schema_version"] = np.int64(1)
        for key in ("python_version", "numpy_version", "scipy_version"):
            f.attrs.pop(key, None)
        for key in [k for k in e.attrs if k.startswith("fpga_")]:
            del e.attrs[key]
