"""Checkpoints: round trip, atomic write, and clear rejection of bad files without unpickling objects."""

import os
import pickle

import pytest
import torch

from agrl_ros.checkpoint import (
    FORMAT_VERSION,
    CheckpointError,
    load_checkpoint,
    load_prior,
    save_checkpoint,
    save_prior,
    shipped_policy_path,
    shipped_prior_path,
)
from agrl_ros.models import PAEKAN, MLPQNetwork

SLOTS = ("ego", "leader", "left_leader", "left_follower", "right_leader", "right_follower")
FEATURES = tuple(f"{s}.{f}" for s in SLOTS for f in ("presence", "x", "y", "vx", "vy", "ax"))
ACTIONS = ("lane_left", "lane_keep", "lane_right")


def _save(path, model=None, **kw):
    model = model or PAEKAN(36, 3)
    return save_checkpoint(path, model, scenario="lane-change", feature_names=FEATURES, action_names=ACTIONS, **kw)


@pytest.mark.parametrize("model", [PAEKAN(36, 3), PAEKAN(36, 3, gate=False), MLPQNetwork(36, 3, dueling=True)])
def test_round_trip(tmp_path, model):
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    path = _save(tmp_path / "p.pt", model, method="kan-idrl", extra={"seed": 3, "note": "x"})
    ckpt = load_checkpoint(path)
    s = torch.rand(5, 36) * 2 - 1
    assert torch.equal(ckpt.model(s), model(s))
    assert not ckpt.model.training
    assert (ckpt.scenario, ckpt.method, ckpt.extra) == ("lane-change", "kan-idrl", {"seed": 3, "note": "x"})
    assert ckpt.feature_names == FEATURES and ckpt.action_names == ACTIONS and ckpt.config == model.config


def test_write_is_atomic_and_leaves_no_temporary(tmp_path):
    path = _save(tmp_path / "p.pt")
    first = path.read_bytes()
    _save(path, PAEKAN(36, 3, hidden=4))
    assert path.read_bytes() != first
    assert sorted(os.listdir(tmp_path)) == ["p.pt"]


def test_failed_write_keeps_the_old_file(tmp_path, monkeypatch):
    path = _save(tmp_path / "p.pt")
    before = path.read_bytes()

    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", boom)
    with pytest.raises(OSError):
        _save(path)
    assert path.read_bytes() == before and sorted(os.listdir(tmp_path)) == ["p.pt"]


def test_truncated_and_garbage_files(tmp_path):
    path = _save(tmp_path / "p.pt")
    data = path.read_bytes()
    (tmp_path / "t.pt").write_bytes(data[: len(data) // 2])
    (tmp_path / "g.pt").write_bytes(b"\x00garbage" * 100)
    for name in ("t.pt", "g.pt"):
        with pytest.raises(CheckpointError, match=name):
            load_checkpoint(tmp_path / name)
    with pytest.raises(CheckpointError, match="no such"):
        load_checkpoint(tmp_path / "missing.pt")


class Exploit:
    def __reduce__(self):
        return (os.system, ("touch PWNED",))


def test_arbitrary_objects_are_never_unpickled(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with open("evil.pt", "wb") as f:
        torch.save({"format": "agrl_ros.checkpoint", "payload": Exploit()}, f)
    with open("evil.pkl", "wb") as f:
        pickle.dump(Exploit(), f)
    for name in ("evil.pt", "evil.pkl"):
        with pytest.raises(CheckpointError, match="never unpickled"):
            load_checkpoint(name)
    assert not (tmp_path / "PWNED").exists()


def _tamper(path, **changes):
    data = torch.load(path, weights_only=True)
    for key, value in changes.items():
        if value is None:
            del data[key]
        else:
            data[key] = value
    torch.save(data, path)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"format": "something.else"}, "not an agrl_ros.checkpoint"),
        ({"format_version": FORMAT_VERSION + 1}, "format version"),
        ({"scenario": None}, "missing keys"),
        ({"feature_names": list(FEATURES[:-1])}, "feature"),
        ({"config": {"kind": "transformer"}}, "cannot build"),
    ],
)
def test_invalid_contents(tmp_path, change, message):
    path = _save(tmp_path / "p.pt")
    _tamper(path, **change)
    with pytest.raises(CheckpointError, match=message):
        load_checkpoint(path)


def test_shape_and_finiteness_are_checked(tmp_path):
    path = _save(tmp_path / "p.pt")
    data = torch.load(path, weights_only=True)
    data["state_dict"]["shared.base_weight"] = torch.zeros(6, 35)
    torch.save(data, path)
    with pytest.raises(CheckpointError, match="shape"):
        load_checkpoint(path)
    data["state_dict"]["shared.base_weight"] = torch.full((6, 36), float("nan"))
    torch.save(data, path)
    with pytest.raises(CheckpointError, match="NaN"):
        load_checkpoint(path)
    torch.save(PAEKAN(36, 3).state_dict(), path)  # a foreign (bare state_dict) torch file
    with pytest.raises(CheckpointError, match="not an agrl_ros.checkpoint"):
        load_checkpoint(path)


def test_prior_round_trip_and_rejection(tmp_path):
    u = torch.rand(36)
    path = save_prior(tmp_path / "prior.pt", u, feature_names=FEATURES, scenario="lane-change", extra={"n": 5})
    prior = load_prior(path)
    assert torch.equal(prior.importance, u) and prior.feature_names == FEATURES and prior.extra == {"n": 5}
    save_prior(path, torch.ones(36), feature_names=FEATURES, scenario="lane-change")
    with pytest.raises(CheckpointError, match="constant"):
        load_prior(path)
    _save(tmp_path / "p.pt")
    with pytest.raises(CheckpointError, match="not an agrl_ros.prior"):
        load_prior(tmp_path / "p.pt")


def test_shipped_policy_and_prior_load():
    ckpt = load_checkpoint(shipped_policy_path())
    assert isinstance(ckpt.model, PAEKAN) and ckpt.model.gate is not None
    assert ckpt.scenario == "lane-change" and ckpt.feature_names == FEATURES and ckpt.action_names == ACTIONS
    prior = load_prior(shipped_prior_path())
    assert prior.feature_names == FEATURES


def test_fleet_plan_names_the_same_shipped_directory():
    from agrl_ros.checkpoint import POLICY_DIR
    from agrl_ros.nodes.fleet import SHIPPED_POLICIES

    assert SHIPPED_POLICIES == POLICY_DIR


def test_a_content_hash_is_checked_before_anything_is_unpickled(tmp_path):
    import hashlib

    from agrl_ros.checkpoint import CheckpointError, file_sha256, load_checkpoint, shipped_policy_path

    shipped = shipped_policy_path()
    good = file_sha256(shipped)
    assert good == hashlib.sha256(shipped.read_bytes()).hexdigest()
    assert load_checkpoint(shipped, good).scenario == "lane-change"
    with pytest.raises(CheckpointError, match="content hash mismatch"):
        load_checkpoint(shipped, "0" * 64)


def test_announcements_are_signed_and_checked():
    from msg_spec import SpecError, checkpoint_payload, decode_checkpoint, encode_json

    key = b"a fleet key of enough bytes"
    signed = checkpoint_payload("/x/a.pt", 3, "lane-change", "agrl", "ab" * 32, key)
    assert decode_checkpoint(encode_json(signed), key)["sha256"] == "ab" * 32
    for bad in ({**signed, "path": "/x/b.pt"}, {k: v for k, v in signed.items() if k != "hmac"}):
        with pytest.raises(SpecError, match="signature"):
            decode_checkpoint(encode_json(bad), key)
    with pytest.raises(SpecError, match="signature"):
        decode_checkpoint(encode_json(signed), b"another key of enough bytes")
    with pytest.raises(SpecError, match="64 hex digits"):
        decode_checkpoint(encode_json({"path": "/x/a.pt", "sha256": "xyz"}))
