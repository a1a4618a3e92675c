"""Checkpoints rebuild the identical model from the file alone; bad files are clear errors."""

from __future__ import annotations

import os
import stat

import pytest

torch = pytest.importorskip("torch", reason="needs the train extra: pip install 'deepvo[train]'")

from deepvo.runtime.errors import ContractError, InputError  # noqa: E402
from deepvo.runtime.files import umask  # noqa: E402
from deepvo.training.checkpoint import load_checkpoint, resolve_checkpoint, save_checkpoint  # noqa: E402
from deepvo.training.config import TrainConfig  # noqa: E402
from deepvo.training.model import DeepVO  # noqa: E402


def test_round_trip_rebuilds_an_identical_model(tmp_path, raft_config):
    torch.manual_seed(3)  # random 'none' RAFT weights: only the saved ones rebuild this model
    model = DeepVO(config=raft_config()).eval()
    train_config = TrainConfig(camera=1, chunk_frames=4)
    save_checkpoint(tmp_path / "a.pt", model=model, train_config=train_config, epoch=7)

    torch.manual_seed(4)  # whatever the global RNG holds now must not matter
    loaded = load_checkpoint(tmp_path / "a.pt")
    assert (loaded.epoch, loaded.camera, loaded.state_reset_period) == (7, 1, 3)
    assert loaded.model_config == model.config and loaded.train_config == train_config
    assert not loaded.model.training
    frames = torch.rand(1, 3, 3, 128, 384) * 2 - 1
    with torch.no_grad():
        expected, got = model(frames), loaded.model(frames)
    for a, b in zip(expected[:2], got[:2]):
        assert torch.equal(a, b)


def test_optimizer_scheduler_and_extra_state_come_back(tmp_path, dis_config):
    model = DeepVO(config=dis_config())
    optimizer = torch.optim.Adam(model.head.parameters(), lr=0.5)
    scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(optimizer, patience=2)
    scheduler.step(1.0)
    save_checkpoint(
        tmp_path / "a.pt",
        model=model,
        train_config=TrainConfig(),
        epoch=1,
        optimizer=optimizer,
        scheduler=scheduler,
        extra={"best_val_loss": 1.0},
    )
    loaded = load_checkpoint(tmp_path / "a.pt")
    assert loaded.optimizer_state["param_groups"][0]["lr"] == 0.5
    assert loaded.scheduler_state["best"] == 1.0
    assert loaded.extra == {"best_val_loss": 1.0}


def test_missing_and_corrupt_files_are_input_errors(tmp_path, dis_config):
    with pytest.raises(InputError, match="does not exist"):
        load_checkpoint(tmp_path / "none.pt")
    save_checkpoint(tmp_path / "a.pt", model=DeepVO(config=dis_config()), train_config=TrainConfig(), epoch=1)
    data = (tmp_path / "a.pt").read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="corrupt"):
        load_checkpoint(tmp_path / "cut.pt")


def test_a_checkpoint_without_its_config_is_a_contract_error(tmp_path, dis_config):
    model = DeepVO(config=dis_config())
    torch.save(
        {"format": "deepvo-checkpoint", "format_version": 1, "model_state": model.state_dict()},
        tmp_path / "a.pt",
    )
    with pytest.raises(ContractError, match="model_config"):
        load_checkpoint(tmp_path / "a.pt")
    torch.save(model.state_dict(), tmp_path / "bare.pt")
    with pytest.raises(ContractError, match="deepvo-checkpoint"):
        load_checkpoint(tmp_path / "bare.pt")


def test_weights_that_do_not_match_the_config_are_a_contract_error(tmp_path, dis_config):
    save_checkpoint(tmp_path / "a.pt", model=DeepVO(config=dis_config()), train_config=TrainConfig(), epoch=1)
    data = torch.load(tmp_path / "a.pt", weights_only=True)
    data["model_config"]["hidden_size"] = 32
    torch.save(data, tmp_path / "b.pt")
    with pytest.raises(ContractError, match="do not match"):
        load_checkpoint(tmp_path / "b.pt")


def test_save_is_atomic_and_leaves_no_temporary(tmp_path, dis_config):
    model = DeepVO(config=dis_config())
    path = tmp_path / "last.pt"
    save_checkpoint(path, model=model, train_config=TrainConfig(), epoch=1)
    save_checkpoint(path, model=model, train_config=TrainConfig(), epoch=2)
    assert load_checkpoint(path).epoch == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]


def test_resolve_checkpoint_takes_a_run_dir_or_a_file(tmp_path):
    (tmp_path / "best.pt").write_bytes(b"")
    (tmp_path / "last.pt").write_bytes(b"")
    assert resolve_checkpoint(tmp_path) == tmp_path / "best.pt"
    assert resolve_checkpoint(tmp_path / "last.pt") == tmp_path / "last.pt"
    with pytest.raises(InputError):
        resolve_checkpoint(tmp_path / "nope.pt")
    (tmp_path / "best.pt").unlink()
    with pytest.raises(InputError, match="no best.pt"):
        resolve_checkpoint(tmp_path)


def test_a_version_1_checkpoint_with_its_duplicated_fields_still_loads(tmp_path, dis_config):
    model = DeepVO(config=dis_config())
    train_config = TrainConfig(camera=2, chunk_frames=6)
    save_checkpoint(tmp_path / "new.pt", model=model, train_config=train_config, epoch=3)
    data = torch.load(tmp_path / "new.pt", weights_only=True)
    assert "camera" not in data and "state_reset_period" not in data  # each field is stored once
    # Version 1 repeated the camera and the reset period beside the train config.
    old = {**data, "format_version": 1, "camera": 2, "state_reset_period": 5}
    torch.save(old, tmp_path / "old.pt")
    loaded = load_checkpoint(tmp_path / "old.pt")
    assert (loaded.epoch, loaded.camera, loaded.state_reset_period) == (3, 2, 5)
    assert loaded.train_config == train_config
    torch.save({**old, "camera": 1}, tmp_path / "inconsistent.pt")
    with pytest.raises(ContractError, match="camera 1 disagrees"):
        load_checkpoint(tmp_path / "inconsistent.pt")


def test_checkpoints_get_the_usual_file_mode_not_0600(tmp_path, dis_config):
    model = DeepVO(config=dis_config(), load_flow_weights=False)
    path = save_checkpoint(tmp_path / "run" / "last.pt", model=model, train_config=TrainConfig(), epoch=0)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask()
    assert load_checkpoint(path).epoch == 0
    assert sorted(os.listdir(path.parent)) == ["last.pt"]  # no temporary file left
