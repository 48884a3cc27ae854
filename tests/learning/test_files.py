"""Model and demonstration files: round trips and clear errors on bad files."""

import json

import numpy as np
import pytest

from services.learning import demos as demos_mod
from services.learning.demos import DemonstrationSet, load_demonstrations, save_demonstrations
from services.learning.model_io import load_model, save_model
from services.learning.pipeline import TrainConfig, reproduce, train, update
from services.learning.preprocess import PreprocessConfig
from services.learning.synthetic import pick_and_insert, winding_entry_exit
from shared.errors import DecodeError, ValidationFailed


@pytest.fixture(scope="module")
def demos():
    return pick_and_insert(n_subjects=4, seed=2)


@pytest.fixture(scope="module")
def model(demos):
    return train(demos, TrainConfig(preprocess=PreprocessConfig(n_samples=150, normalise=["elbow"]), n_components=6))


def test_demonstrations_round_trip(tmp_path, demos):
    p = save_demonstrations(demos, tmp_path / "d.npz")
    back = load_demonstrations(p)
    assert back.channels == demos.channels and back.subjects == demos.subjects and back.rate_hz == 125.0
    for a, b in zip(back.trials, demos.trials):
        np.testing.assert_array_equal(a, b)


def test_model_round_trip(tmp_path, model):
    p = save_model(model, tmp_path / "m.npz")
    back = load_model(p)
    np.testing.assert_array_equal(back.gmm.covariances, model.gmm.covariances)
    assert back.dims == model.dims and back.normalise == model.normalise
    assert back.training["n_trials"] == 4 and back.preprocess == model.preprocess
    t = np.linspace(0, 1, 20)[:, None]
    np.testing.assert_allclose(back.predict(t)[0], model.predict(t)[0])


def test_truncated_model_file(tmp_path, model):
    p = save_model(model, tmp_path / "m.npz")
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(DecodeError, match="truncated"):
        load_model(p)


def test_future_and_foreign_files(tmp_path, model):
    p = save_model(model, tmp_path / "m.npz")
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays.pop("meta")))
    meta["version"] = 99
    demos_mod.atomic_savez(tmp_path / "future.npz", meta, arrays)
    with pytest.raises(DecodeError, match="newer"):
        load_model(tmp_path / "future.npz")
    meta["version"] = 1
    demos_mod.atomic_savez(tmp_path / "nocov.npz", meta, {k: v for k, v in arrays.items() if k != "covariances"})
    with pytest.raises(DecodeError, match="missing"):
        load_model(tmp_path / "nocov.npz")
    with pytest.raises(DecodeError, match="flexcell.model"):
        load_model(save_demonstrations(pick_and_insert(n_subjects=1), tmp_path / "d.npz"))
    (tmp_path / "junk.npz").write_text("hello")
    with pytest.raises(DecodeError, match="not an npz"):
        load_demonstrations(tmp_path / "junk.npz")
    with pytest.raises(DecodeError, match="there is none"):
        load_model(tmp_path / "missing.npz")
    np.savez(tmp_path / "plain.npz", a=np.zeros(3))
    with pytest.raises(DecodeError, match="meta"):
        load_model(tmp_path / "plain.npz")


def test_demonstration_validation():
    with pytest.raises(ValidationFailed, match="shape"):
        DemonstrationSet([np.zeros((5, 2))], ["s"], ["a", "b", "c"])
    with pytest.raises(ValidationFailed, match="NaN"):
        DemonstrationSet([np.array([[np.nan]])], ["s"], ["a"])
    with pytest.raises(ValidationFailed, match="one subject per trial"):
        DemonstrationSet([np.zeros((5, 1))], [], ["a"])


def test_update_and_reproduce(model):
    new = pick_and_insert(n_subjects=1, seed=11)
    upd, res = update(model, new)
    assert res.method == "generative" and upd.training["n_trials"] == 5
    assert len(upd.training["updates"]) == 1
    _t, mean, cov = reproduce(upd, 50)
    assert mean.shape == (50, 6) and cov.shape == (50, 6, 6)
    with pytest.raises(ValidationFailed, match="channels"):
        update(model, winding_entry_exit(n_subjects=1, n_tasks=1))


def test_winding_model_direct_update():
    d = winding_entry_exit(n_subjects=6, n_tasks=4, n_poles=6)
    cfg = TrainConfig(preprocess=PreprocessConfig(smoothing="none", remove_still=False, n_samples=None, time_channel=None),
                      inputs=["alpha_w", "alpha_h", "beta_w", "beta_h"], k_max=8)
    m = train(d, cfg)
    assert m.outputs == ["gamma_x", "gamma_y", "lambda_x", "lambda_y"]
    mean, cov = m.predict(np.array([[14.0, 30.0, 16.0, 28.5]]))
    assert mean.shape == (1, 4) and np.isfinite(cov).all()
    _upd, res = update(m, winding_entry_exit(n_subjects=1, n_tasks=1, seed=5))
    assert res.method == "direct"
