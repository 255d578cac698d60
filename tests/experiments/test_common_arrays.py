"""experiments.common.save_arrays / load_arrays: nested figure data as an .npz that never runs code."""

import numpy as np
import pytest

from anticipatory.experiments.common import load_arrays, save_arrays


def test_nested_arrays_round_trip_with_their_containers(tmp_path):
    rng = np.random.default_rng(0)
    obj = {"demos": [(rng.normal(size=(5, 2)), rng.normal(size=(5, 2)))], "maps": {"total": rng.normal(size=(3, 3))},
           "X": [rng.normal(size=4), rng.normal(size=6)], "n": 3}
    save_arrays(tmp_path / "f.npz", obj)
    back = load_arrays(tmp_path / "f.npz")
    assert isinstance(back["demos"], list) and isinstance(back["demos"][0], tuple)
    np.testing.assert_array_equal(back["demos"][0][1], obj["demos"][0][1])
    np.testing.assert_array_equal(back["maps"]["total"], obj["maps"]["total"])
    assert [x.shape for x in back["X"]] == [(4,), (6,)] and int(back["n"]) == 3


def test_a_pickled_file_is_refused(tmp_path):
    """An .npz holding an object array (a pickle) is not loaded: a results folder never runs code."""
    np.savez(tmp_path / "evil.npz", __layout__=np.array('{"array": "x"}'), x=np.array([object()], dtype=object))
    with pytest.raises(ValueError, match="allow_pickle"):
        load_arrays(tmp_path / "evil.npz")
    with pytest.raises(TypeError):
        save_arrays(tmp_path / "o.npz", {"a": np.array([object()], dtype=object)})
