import numpy as np
import pytest
import torch

from omgs_engine.state_io import load_state, save_state


def test_nested_state_roundtrip(tmp_path):
    state = {
        "poses": np.arange(32, dtype=np.float64).reshape(2, 4, 4),
        "scalar": np.array(7),
        "params": {"means": torch.randn(5, 3), "ids": torch.arange(5)},
        "meta": {"n": 3, "name": "kf", "flags": [True, None, 1.5]},
        "list": [np.zeros(2, np.uint8), {"x": torch.ones(1)}],
    }
    save_state(tmp_path, "s", state)
    back = load_state(tmp_path, "s")
    np.testing.assert_array_equal(back["poses"], state["poses"])
    assert back["scalar"].shape == () and int(back["scalar"]) == 7
    assert isinstance(back["poses"], np.ndarray) and isinstance(back["params"]["means"], torch.Tensor)
    assert torch.equal(back["params"]["ids"], state["params"]["ids"])
    assert back["meta"] == state["meta"]
    assert back["list"][0].dtype == np.uint8 and torch.equal(back["list"][1]["x"], torch.ones(1))


def test_views_sharing_memory(tmp_path):
    base = torch.arange(10.0)
    arr = np.arange(6.0)
    save_state(tmp_path, "v", {"a": base[:5], "b": base[5:], "c": arr[:3], "d": arr[3:]})
    back = load_state(tmp_path, "v")
    assert torch.equal(back["b"], base[5:]) and np.array_equal(back["d"], arr[3:])


def test_rejects_unsavable(tmp_path):
    with pytest.raises(TypeError):
        save_state(tmp_path, "bad", {"f": object()})
    with pytest.raises(FileNotFoundError):
        load_state(tmp_path, "missing")
