import json
import math

import numpy as np
import pytest
import torch

from anticipatory.lfd.io import atomic_write_bytes, to_jsonable


def test_to_jsonable_converts_arrays_tensors_and_non_finite():
    out = to_jsonable({"a": np.arange(3), "t": torch.tensor([1.5, math.nan]), 2: (np.float32(2.0), np.int64(4))})
    assert out == {"a": [0, 1, 2], "t": [1.5, None], "2": [2.0, 4]}
    json.dumps(out, allow_nan=False)


def test_atomic_write_replaces_whole_file_and_leaves_no_temporaries(tmp_path, monkeypatch):
    p = tmp_path / "state.bin"
    atomic_write_bytes(p, b"old")
    import os

    def boom(*_):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        atomic_write_bytes(p, b"new")
    assert p.read_bytes() == b"old"  # a failed write never tears the previous state
    assert [f.name for f in tmp_path.iterdir()] == ["state.bin"]
