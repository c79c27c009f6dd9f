"""Encoding, decoding and validation of every agrl message: the only place that knows the byte layouts.

Array messages are ``std_msgs/Float64MultiArray`` (``Int64MultiArray`` for the maneuver). Their leading
``layout.data_offset = 4`` elements are the header ``episode, step, stamp_sec, stamp_nanosec`` (float64 holds
these integers exactly), then the body, described by labelled ``layout.dim`` entries (ROS convention:
``stride`` of dim i is the product of the sizes of dims i..end). Float64 rather than Float32: a float32
cannot hold a nanosecond field exactly, and the header must round-trip bit for bit so that a maneuver can be
matched to the observation it answers.

Decoders are duck-typed on ``.layout.data_offset``, ``.layout.dim[i].label/size`` and ``.data``, so they read
rclpy messages and rosbags-deserialised messages (offline training from a bag) alike. Every decoder raises
:class:`SpecError` with a human-readable reason; nothing here logs or decides what to do about it.
"""

from __future__ import annotations

import array
import json
import math
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np

from msg_spec.observation import OBSERVATION
from msg_spec.topics import (
    HEADER_FIELDS,
    HEADER_SIZE,
    SPEC_VERSION,
    STEP_FIELDS,
    SUPERVISOR_FIELDS,
    transition_fields,
)

# Header values must be integers a float64 holds exactly (and an int64 maneuver can echo): 2**53 is both
# bounds. A header of 1e19 would otherwise pass as an "integer" and overflow the int64 answer.
HEADER_LIMIT = 2**53


class SpecError(ValueError):
    """A message does not follow the agrl topic contract; ``str(err)`` says why."""


class StepKey(NamedTuple):
    """Which step a message belongs to: a maneuver answers exactly the observation with the same key."""

    episode: int
    step: int
    sec: int
    nanosec: int

    @classmethod
    def at(cls, episode: int, step: int, sim_time: float) -> StepKey:
        sec = int(math.floor(sim_time))
        nanosec = min(int(round((sim_time - sec) * 1e9)), 999_999_999)
        return cls(int(episode), int(step), sec, nanosec)

    @property
    def time(self) -> float:
        return self.sec + self.nanosec * 1e-9


NO_KEY = StepKey(-1, -1, 0, 0)  # a maneuver answering an observation whose header could not be read


class GapCounter:
    """Messages that never arrived, counted from gaps in the (episode, step) sequence.

    The bridge numbers the steps of each episode 0, 1, 2, ... and publishes each once, so a jump means a
    message was lost (a depth-10 queue overflowed, or nobody was subscribed); DDS itself does not report it.
    A message that arrived but was rejected is not lost: a readable header is passed to ``see`` like any
    other, and one whose header cannot be read is passed to ``see_unplaced``, which fills (part of) the gap
    before the next readable header. A lower episode, or a step at or below the last one, starts a new
    sequence (a new run or a test probe).
    """

    def __init__(self) -> None:
        self.last: tuple[int, int] | None = None
        self.lost = 0
        self.unplaced = 0  # arrived since the last readable header, with no readable header of their own

    def see(self, episode: int, step: int) -> int:
        """Record a message; how many were lost just before it."""
        gap = 0
        if self.last is not None:
            last_episode, last_step = self.last
            if episode == last_episode and step > last_step + 1:
                gap = step - last_step - 1
            elif episode > last_episode:
                gap = step  # the first steps of this episode never arrived (the last one's tail is unknown)
        gap -= min(gap, self.unplaced)
        self.unplaced = 0
        self.last = (episode, step)
        self.lost += gap
        return gap

    def see_unplaced(self) -> None:
        """Record a message that arrived without a readable header."""
        self.unplaced += 1


# --------------------------------------------------------------------------------------------------------
# layouts


def _layout(dims: Sequence[tuple[str, int]]) -> Any:
    """A MultiArrayLayout with the header in the padding and the labelled body dims."""
    from std_msgs.msg import MultiArrayDimension, MultiArrayLayout

    sizes = [size for _, size in dims]
    strides = [int(np.prod(sizes[i:])) for i in range(len(sizes))]
    return MultiArrayLayout(
        dim=[
            MultiArrayDimension(label=label, size=size, stride=stride)
            for (label, size), stride in zip(dims, strides, strict=True)
        ],
        data_offset=HEADER_SIZE,
    )


class ArrayCodec:
    """Encoder/decoder of one array topic's layout: fixed body dims, header in the padding.

    Encoding reuses one message object and one layout (the nodes publish at every step; the message is
    serialised synchronously by ``publish``, so reusing it is safe).
    """

    def __init__(self, dims: Sequence[tuple[str, int]], integer: bool = False) -> None:
        self.dims = tuple((str(label), int(size)) for label, size in dims)
        self.size = int(np.prod([s for _, s in self.dims])) if self.dims else 0
        sizes = [s for _, s in self.dims]
        self.strides = tuple(int(np.prod(sizes[i:])) for i in range(len(sizes)))  # ROS convention
        self.integer = integer
        self._msg: Any = None

    def message(self) -> Any:
        if self._msg is None:
            from std_msgs.msg import Float64MultiArray, Int64MultiArray

            self._msg = (Int64MultiArray if self.integer else Float64MultiArray)()
            self._msg.layout = _layout(self.dims)
        return self._msg

    def encode(self, key: StepKey, body: np.ndarray | Sequence[float], fresh: bool = False) -> Any:
        """The message for ``body`` (any shape with ``self.size`` elements) at ``key``."""
        flat = np.asarray(body).reshape(-1)
        if flat.size != self.size:
            raise SpecError(f"body has {flat.size} values, layout {self.dims} needs {self.size}")
        if fresh:
            saved, self._msg = self._msg, None
            msg = self.message()
            self._msg = saved
        else:
            msg = self.message()
        if self.integer:
            msg.data = array.array("q", (*key, *flat.astype(np.int64).tolist()))
        else:
            msg.data = array.array("d", (*key, *flat.astype(np.float64).tolist()))
        return msg

    def decode(self, msg: Any) -> tuple[StepKey, np.ndarray]:
        """``(key, body)``, body shaped by the dims; raises SpecError on any layout mismatch."""
        key = decode_header(msg)
        try:
            dims = [(str(d.label), int(d.size)) for d in msg.layout.dim]
            strides = tuple(int(d.stride) for d in msg.layout.dim)
            data = np.asarray(msg.data, dtype=np.float64)
        except (AttributeError, TypeError, ValueError) as err:
            raise SpecError(f"unknown layout: not a MultiArray ({err})") from None
        if tuple(dims) != self.dims:
            raise SpecError(f"unknown layout: dims {dims}, expected {list(self.dims)}")
        if strides != self.strides:  # a foreign writer's stride 0 would index every element as the first
            raise SpecError(
                f"unknown layout: strides {list(strides)}, expected {list(self.strides)} "
                "(dim[k].stride = product of the sizes of dims k and after)"
            )
        if data.size != HEADER_SIZE + self.size:
            raise SpecError(f"wrong length: {data.size} values, expected {HEADER_SIZE} header + {self.size}")
        body = data[HEADER_SIZE:]
        shape = tuple(s for _, s in self.dims)
        return key, body.reshape(shape) if len(shape) > 1 else body


def decode_header(msg: Any) -> StepKey:
    """The step key of any agrl array message; SpecError if the header is missing or malformed."""
    try:
        offset = int(msg.layout.data_offset)
        data = msg.data
        n = len(data)
        head = [float(data[i]) for i in range(min(n, HEADER_SIZE))]
    except (AttributeError, TypeError, ValueError, OverflowError) as err:
        raise SpecError(f"unknown layout: not a MultiArray ({err})") from None
    if offset != HEADER_SIZE:
        raise SpecError(f"unknown layout: data_offset {offset}, expected {HEADER_SIZE} ({', '.join(HEADER_FIELDS)})")
    if n < HEADER_SIZE:
        raise SpecError(f"wrong length: {n} values, shorter than the {HEADER_SIZE}-value header")
    if not all(math.isfinite(v) and v == int(v) for v in head):
        raise SpecError(f"header {head} is not four integers ({', '.join(HEADER_FIELDS)})")
    episode, step, sec, nanosec = (int(v) for v in head)
    if not (
        0 <= episode < HEADER_LIMIT
        and 0 <= step < HEADER_LIMIT
        and 0 <= sec < HEADER_LIMIT
        and 0 <= nanosec < 1_000_000_000
    ):
        raise SpecError(
            f"header out of range: episode {episode}, step {step}, stamp sec {sec}, nanosec {nanosec} "
            f"(each in [0, 2**53), nanosec below 1e9)"
        )
    return StepKey(episode, step, sec, nanosec)


def check_finite_in_range(values: np.ndarray, what: str, bound: float | None = 1.0) -> None:
    """SpecError naming the first NaN/Inf or out-of-range element (with its index). The range is closed and
    exact, [-bound, bound] in float64 with no tolerance: the bridge clips in float64 before its float32 cast,
    which holds ±1 exactly, so 1.0000000000000002 is out of range."""
    if values.size:  # the common case in two NumPy calls: a NaN makes the max NaN, and both comparisons False
        top = np.abs(values).max()
        if (top < np.inf) if bound is None else (top <= bound):
            return
    bad = ~np.isfinite(values)
    if bad.any():
        i = int(np.flatnonzero(bad.reshape(-1))[0])
        raise SpecError(f"{what} has NaN or Inf ({int(bad.sum())} values; first at index {i}: {values.flat[i]})")
    if bound is not None:
        out = np.abs(values) > bound
        if out.any():
            i = int(np.flatnonzero(out.reshape(-1))[0])
            raise SpecError(
                f"{what} out of range [-{bound}, {bound}] ({int(out.sum())} values; first at index {i}: "
                f"{values.flat[i]})"
            )


# --------------------------------------------------------------------------------------------------------
# per-topic codecs


class ObservationCodec(ArrayCodec):
    """``observation``: dim [feature: F], every value finite and in [-1, 1]."""

    def __init__(self, n_features: int) -> None:
        super().__init__([("feature", n_features)])
        self.n_features = n_features

    def decode(self, msg: Any) -> tuple[StepKey, np.ndarray]:
        key, body = super().decode(msg)
        check_finite_in_range(body, "observation")  # in float64: 1e300 is out of range, not "Inf"
        return key, body.astype(np.float32)


class ManeuverCodec(ArrayCodec):
    """``maneuver``: Int64MultiArray, dim [field: 2] = action index, explored flag."""

    def __init__(self, n_actions: int) -> None:
        super().__init__([("field", 2)], integer=True)
        self.n_actions = n_actions

    def encode_action(self, key: StepKey, action: int, explored: bool = False) -> Any:
        msg = self.message()  # encode() without the array round trip: this is on the lock-step path
        msg.data = array.array("q", (*key, int(action), int(bool(explored))))
        return msg

    def decode(self, msg: Any) -> tuple[StepKey, int, bool]:  # type: ignore[override]
        key, body = super().decode(msg)
        if not np.isfinite(body).all() or (body != np.round(body)).any():
            raise SpecError(f"maneuver fields {body.tolist()} are not integers")
        action, explored = int(body[0]), int(body[1])
        if not 0 <= action < self.n_actions:
            raise SpecError(f"action {action} out of range for {self.n_actions} actions")
        if explored not in (0, 1):
            raise SpecError(f"explored flag {explored} is not 0 or 1")
        return key, action, bool(explored)


def relevance_codec(n_actions: int, n_features: int) -> ArrayCodec:
    """``attribution/relevance``: dims [action: A, feature: F]."""
    return ArrayCodec([("action", n_actions), ("feature", n_features)])


def per_action_codec(n_actions: int) -> ArrayCodec:
    """``attribution/sensitivity`` and ``q_values``: dim [action: A]."""
    return ArrayCodec([("action", n_actions)])


class StepCodec(ArrayCodec):
    """``step``: dim [field: 10] = STEP_FIELDS (reward, the step info of CONVENTIONS, flags, action)."""

    def __init__(self) -> None:
        super().__init__([("field", len(STEP_FIELDS))])

    def encode_step(
        self, key: StepKey, reward: float, info: dict[str, Any], terminated: bool, truncated: bool, action: int
    ) -> Any:
        values = {"reward": reward, "terminated": terminated, "truncated": truncated, "action": action}
        row = [float(values[f] if f in values else info.get(f, 0.0)) for f in STEP_FIELDS]
        return self.encode(key, row)

    def decode_step(self, msg: Any) -> tuple[StepKey, dict[str, float]]:
        key, body = self.decode(msg)
        return key, dict(zip(STEP_FIELDS, body.tolist(), strict=True))


class Transition(NamedTuple):
    key: StepKey
    obs: np.ndarray
    action: int
    reward: float
    next_obs: np.ndarray
    terminated: bool
    truncated: bool


class TransitionCodec(ArrayCodec):
    """``replay``: dim [field: 2F+4] = s (F), action, reward, s' (F), terminated, truncated."""

    def __init__(self, n_features: int, n_actions: int) -> None:
        super().__init__([("field", len(transition_fields(n_features)))])
        self.n_features, self.n_actions = n_features, n_actions
        self._row = np.empty(2 * n_features + 4)

    def encode_transition(
        self,
        key: StepKey,
        obs: np.ndarray,
        action: int,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        truncated: bool,
    ) -> Any:
        f, row = self.n_features, self._row
        row[:f], row[f], row[f + 1], row[f + 2 : 2 * f + 2] = obs, action, reward, next_obs
        row[2 * f + 2], row[2 * f + 3] = float(terminated), float(truncated)
        return self.encode(key, row)

    def decode_transition(self, msg: Any) -> Transition:
        key, row = self.decode(msg)
        f = self.n_features
        check_finite_in_range(row, "transition", bound=None)
        check_finite_in_range(row[:f], "transition obs")  # in float64, before the cast could overflow
        check_finite_in_range(row[f + 2 : 2 * f + 2], "transition next_obs")
        obs, next_obs = row[:f].astype(np.float32), row[f + 2 : 2 * f + 2].astype(np.float32)
        action = int(row[f])
        if action != row[f] or not 0 <= action < self.n_actions:
            raise SpecError(f"transition action {row[f]} is not an index below {self.n_actions}")
        terminated, truncated = float(row[2 * f + 2]), float(row[2 * f + 3])
        if terminated not in (0.0, 1.0) or truncated not in (0.0, 1.0):  # bool(2.0) would train on a typo
            raise SpecError(f"transition flags terminated {terminated}, truncated {truncated} are not 0 or 1")
        return Transition(key, obs, action, float(row[f + 1]), next_obs, terminated == 1.0, truncated == 1.0)


# --------------------------------------------------------------------------------------------------------
# JSON topics (std_msgs/String): events and announcements, rare enough that readability wins


def encode_json(payload: dict[str, Any]) -> Any:
    from std_msgs.msg import String

    return String(data=json.dumps(payload, sort_keys=True, default=_jsonable))


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def decode_json(msg: Any, required: Sequence[str] = ()) -> dict[str, Any]:
    try:
        payload = json.loads(msg.data)
    except (AttributeError, TypeError, ValueError) as err:
        raise SpecError(f"not a JSON object: {err}") from None
    if not isinstance(payload, dict):
        raise SpecError(f"not a JSON object: {type(payload).__name__}")
    missing = [k for k in required if k not in payload]
    if missing:
        raise SpecError(f"JSON message lacks {missing}")
    return payload


def spec_payload(
    scenario: str,
    feature_names: Sequence[str],
    action_names: Sequence[str],
    observation: Mapping[str, float] | None = None,
    lanes_count: int | None = None,
) -> dict[str, Any]:
    """What the bridge latches on ``spec``: enough for any subscriber to label every array and, with its env's
    ``observation`` ranges and ``lanes_count`` (optional: a reader without them takes ``msg_spec``'s defaults
    for the scenario), to decode the observation into metres and lanes as the supervisor does."""
    payload: dict[str, Any] = {
        "version": SPEC_VERSION,
        "scenario": scenario,
        "feature_names": list(feature_names),
        "action_names": list(action_names),
        "header_fields": list(HEADER_FIELDS),
        "step_fields": list(STEP_FIELDS),
    }
    if observation is not None:
        payload["observation"] = {key: float(value) for key, value in observation.items()}
    if lanes_count is not None:
        payload["lanes_count"] = int(lanes_count)
    return payload


def decode_spec(msg: Any) -> dict[str, Any]:
    """The bridge's ``spec`` JSON; SpecError unless it names a scenario and lists feature and action names, and
    any ``observation`` ranges it gives are ``msg_spec.observation.OBSERVATION``'s keys with finite values > 0
    and any ``lanes_count`` is an integer >= 1."""
    spec = decode_json(msg, ("scenario", "feature_names", "action_names"))
    for key in ("feature_names", "action_names"):
        if not isinstance(spec[key], list) or not all(isinstance(n, str) for n in spec[key]):
            raise SpecError(f"spec {key} is not a list of strings")
    ranges = spec.get("observation", {})
    if not isinstance(ranges, dict):
        raise SpecError("spec observation is not a JSON object of ranges")
    unknown = sorted(set(ranges) - set(OBSERVATION))
    if unknown:
        raise SpecError(f"spec observation has unknown ranges {unknown} (known: {', '.join(OBSERVATION)})")
    for key, value in ranges.items():
        try:  # an integer too large for a float (JSON allows one) is an OverflowError, not a non-finite float
            number = float(value) if isinstance(value, int | float) and not isinstance(value, bool) else math.nan
        except OverflowError:
            number = math.inf
        if not math.isfinite(number) or number <= 0:
            raise SpecError(f"spec observation {key}={value!r:.20} is not a finite number > 0")
    lanes = spec.get("lanes_count", 1)
    if isinstance(lanes, bool) or not isinstance(lanes, int) or lanes < 1:
        raise SpecError(f"spec lanes_count={lanes!r} is not an integer >= 1")
    return spec


def spec_mismatch(
    spec: dict[str, Any], scenario: str, feature_names: Sequence[str], action_names: Sequence[str]
) -> str | None:
    """None when ``spec`` (the bridge's or a bag's) has this scenario, features and actions; else what differs,
    e.g. ``"scenario 'yielding' vs 'lane-change', 42 vs 36 features"``."""
    diffs = []
    if spec.get("scenario") != scenario:
        diffs.append(f"scenario {spec.get('scenario')!r} vs {scenario!r}")
    for what, ours in (("features", feature_names), ("actions", action_names)):
        theirs = spec.get(f"{what[:-1]}_names") or []
        if tuple(theirs) != tuple(ours):
            same = len(theirs) == len(ours)
            diffs.append(f"{len(theirs)} vs {len(ours)} {what}" + (" with other names" if same else ""))
    return ", ".join(diffs) or None


def checkpoint_payload(
    path: str, step: int, scenario: str, method: str, sha256: str | None = None, key: bytes | None = None
) -> dict[str, Any]:
    """A checkpoint announcement; ``sha256`` (the file's content hash) lets a reader verify the bytes it loads,
    ``key`` (a fleet's shared secret) adds an HMAC-SHA256 of the rest (``announcement_hmac``)."""
    payload: dict[str, Any] = {"path": str(path), "step": int(step), "scenario": scenario, "method": method}
    if sha256 is not None:
        payload["sha256"] = sha256
    if key is not None:
        payload["hmac"] = announcement_hmac(payload, key)
    return payload


def announcement_hmac(payload: dict[str, Any], key: bytes) -> str:
    """HMAC-SHA256 (hex) of an announcement's canonical JSON (sorted keys, no spaces), its "hmac" left out."""
    import hashlib
    import hmac

    body = json.dumps({k: v for k, v in payload.items() if k != "hmac"}, sort_keys=True, separators=(",", ":"))
    return hmac.new(key, body.encode(), hashlib.sha256).hexdigest()


def decode_checkpoint(msg: Any, key: bytes | None = None) -> dict[str, Any]:
    """A checkpoint announcement: a non-empty path, an optional 64-hex-digit ``sha256``; with ``key``, a valid
    ``hmac`` is required (SpecError "signature" otherwise)."""
    import hmac

    payload = decode_json(msg, ("path",))
    if not isinstance(payload["path"], str) or not payload["path"]:
        raise SpecError(f"checkpoint path {payload['path']!r} is not a non-empty string")
    digest = payload.get("sha256")
    if digest is not None and not (
        isinstance(digest, str) and len(digest) == 64 and all(c in "0123456789abcdefABCDEF" for c in digest)
    ):
        raise SpecError(f"checkpoint sha256 {digest!r} is not 64 hex digits")
    if key is not None:
        signature = payload.get("hmac")
        if not isinstance(signature, str) or not hmac.compare_digest(signature, announcement_hmac(payload, key)):
            raise SpecError(f"checkpoint announcement for {payload['path']} has a missing or wrong signature (hmac)")
    return payload


def supervisor_payload(
    key: StepKey,
    mode: str,
    proposed: int,
    sent: int,
    explored: bool,
    rule: str,
    margins: dict[str, float],
    action_names: Sequence[str],
) -> dict[str, Any]:
    """One ``decision/supervisor`` message: a vetoed decision at step ``key``. A margin that is not finite
    (a rule with nothing to measure: no leader, no follower) is written as null, so that the message stays
    strict JSON (``Infinity`` is not)."""
    return {
        **dict(zip(HEADER_FIELDS, key, strict=True)),
        "mode": mode,
        "proposed": int(proposed),
        "proposed_name": action_names[proposed],
        "sent": int(sent),
        "sent_name": action_names[sent],
        "explored": bool(explored),
        "rule": rule,
        "margins": {name: (float(m) if math.isfinite(m) else None) for name, m in margins.items()},
    }


def decode_supervisor(msg: Any, n_actions: int) -> tuple[StepKey, dict[str, Any]]:
    """A ``decision/supervisor`` message: ``(key, payload)``; SpecError if a field is missing or malformed."""
    payload = decode_json(msg, SUPERVISOR_FIELDS)
    head = [payload[f] for f in HEADER_FIELDS]
    if not all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v < HEADER_LIMIT for v in head):
        raise SpecError(f"supervisor header {head} is not four integers in [0, 2**53)")
    key = StepKey(*head)
    for field in ("proposed", "sent"):
        value = payload[field]
        if not (isinstance(value, int) and not isinstance(value, bool) and 0 <= value < n_actions):
            raise SpecError(f"supervisor {field} {value!r} is not an action index below {n_actions}")
    if not isinstance(payload["rule"], str) or not payload["rule"]:
        raise SpecError(f"supervisor rule {payload['rule']!r} is not a rule name (a message is a veto)")
    margins = payload["margins"]
    if not isinstance(margins, dict) or not all(
        m is None or (isinstance(m, int | float) and not isinstance(m, bool)) for m in margins.values()
    ):
        raise SpecError(f"supervisor margins {margins!r} are not a name -> number (or null) object")
    return key, payload


def check_answer(pending: StepKey | None, answer: StepKey) -> str | None:
    """None when ``answer`` is the maneuver for the ``pending`` observation, else why it is not applied."""
    if pending is None:
        return f"maneuver for episode {answer.episode} step {answer.step} arrived with no observation pending"
    if answer == pending:
        return None
    if (answer.episode, answer.step) < (pending.episode, pending.step):
        return (
            f"stale maneuver for episode {answer.episode} step {answer.step} (waiting for {pending.episode}/"
            f"{pending.step})"
        )
    return f"mismatched maneuver {tuple(answer)} for pending observation {tuple(pending)}"
