"""The wire codec: every payload the nodes exchange, encoded and decoded in one place.

Each payload is a JSON object in a ``std_msgs/String`` (or a service reply's ``message``) that
carries ``"schema": "<name>/<version>"`` and validates against
``msg_schemas/<name>.schema.json`` on encode and on decode. Numeric arrays travel as
one string each, dtype, shape and base64 of the little-endian bytes (see
``common.schema.json``): a 32-copy transition batch is then ~14 KB and validates with one
pattern check per array, where nested integer lists would cost thousands of per-item checks. Nodes never build or parse JSON themselves.

A rejected payload raises :class:`WireError` whose ``kind`` is what the diagnostics count and
whose message names the schema, the field and what was expected.
"""

from __future__ import annotations

import binascii
import json
import math
from dataclasses import dataclass
from enum import Enum
from functools import lru_cache
from typing import Any, Mapping, Sequence

import numpy as np

from worldcloner_ros.envs.novgrid import action_range_error
from worldcloner_ros.schemas import Schemas, SchemaViolation, WrongTag, default_schemas, stamp, tag

class RejectKind(str, Enum):
    """Why a payload was rejected; each kind is one diagnostics counter."""

    MALFORMED_JSON = "malformed_json"
    SCHEMA_VERSION = "wrong_schema_version"
    SCHEMA_INVALID = "schema_invalid"
    CONTENT = "invalid_content"
    ENV_ID = "unknown_env_id"
    BATCH_SIZE = "wrong_batch_size"
    SEQUENCE = "out_of_sequence"


class WireError(ValueError):
    """A payload that does not honour the wire contract."""

    def __init__(self, kind: RejectKind, message: str) -> None:
        super().__init__(message)
        self.kind = kind


class Codec:
    """Encode and decode payloads by name against the schemas of ``msg_schemas/``."""

    def __init__(self, schemas: Schemas | None = None) -> None:
        self.schemas = schemas or default_schemas()

    @property
    def names(self) -> tuple[str, ...]:
        return self.schemas.names

    def schema(self, name: str) -> dict[str, Any]:
        return self.schemas.schema(name)

    def validate(self, name: str, payload: Any) -> None:
        """Raise :class:`WireError` unless ``payload`` is a valid ``name`` payload."""
        try:
            self.schemas.check(name, payload)
        except WrongTag as error:
            raise WireError(RejectKind.SCHEMA_VERSION, str(error)) from None
        except SchemaViolation as error:
            raise WireError(RejectKind.SCHEMA_INVALID, str(error)) from None

    def encode(self, name: str, payload: Mapping[str, Any]) -> str:
        """Stamp ``"schema"``, validate and serialise (a failure here is a bug in the sender)."""
        stamped = stamp(name, payload)
        self.validate(name, stamped)
        return json.dumps(stamped, separators=(",", ":"), allow_nan=False)

    def decode(self, name: str, text: str) -> dict[str, Any]:
        """Parse and validate a received ``name`` payload."""
        try:
            payload = json.loads(text, parse_constant=_reject_constant)
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError, ValueError) as exc:
            raise WireError(RejectKind.MALFORMED_JSON, f"{tag(name)}: malformed JSON ({exc})") from None
        self.validate(name, payload)
        return payload


def _reject_constant(name: str) -> Any:
    """NaN and +-Infinity are not JSON (RFC 8259); Python's parser accepts them unless told."""
    raise ValueError(f"{name} is not a JSON number")


@lru_cache(maxsize=1)
def default_codec() -> Codec:
    """The codec over the package's own ``msg_schemas/`` (built once per process)."""
    return Codec()


# -- numeric arrays ---------------------------------------------------------------------------


#: Separator of dtype, shape and data in an encoded array; ``x`` separates dimensions.
_ARRAY_SEP, _DIM_SEP = ":", "x"


#: Wire dtypes and their little-endian numpy forms.
_WIRE_DTYPES = {name: np.dtype(name).newbyteorder("<") for name in ("uint8", "int32", "int64", "float32", "bool")}
#: Wire name of each numpy dtype (``dtype.name`` is a slow Python property).
_DTYPE_NAMES = {np.dtype(name): name for name in _WIRE_DTYPES}


def encode_array(array: np.ndarray) -> str:
    """``"<dtype>:<d0>x<d1>...:<base64>"`` of the little-endian bytes (``common.schema.json``)."""
    array = np.asarray(array)
    if array.dtype.byteorder == ">":
        array = array.astype(array.dtype.newbyteorder("<"))
    name = _DTYPE_NAMES.get(array.dtype) or array.dtype.name
    shape = _DIM_SEP.join(map(str, array.shape))
    return f"{name}{_ARRAY_SEP}{shape}{_ARRAY_SEP}{binascii.b2a_base64(array.tobytes(), newline=False).decode('ascii')}"


def decode_array(text: str, where: str, dtype: str, shape: Sequence[int | None]) -> np.ndarray:
    """The array in ``text``, checked to be ``dtype`` with ``shape`` (``None`` = any length)."""
    got_dtype, dims, data = text.split(_ARRAY_SEP)
    if got_dtype != dtype:
        raise WireError(RejectKind.CONTENT, f"{where}: dtype {got_dtype!r}, expected {dtype!r}")
    got = tuple(int(d) for d in dims.split(_DIM_SEP)) if dims else ()
    if len(got) != len(shape) or any(want is not None and g != want for g, want in zip(got, shape)):
        want_text = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise WireError(RejectKind.CONTENT, f"{where}: shape {got}, expected {want_text}")
    try:
        raw = binascii.a2b_base64(data, strict_mode=True)
    except ValueError as exc:
        raise WireError(RejectKind.CONTENT, f"{where}: bad base64 ({exc})") from None
    wire_dtype = _WIRE_DTYPES[dtype]
    if len(raw) != wire_dtype.itemsize * math.prod(got):
        raise WireError(RejectKind.CONTENT, f"{where}: {len(raw)} bytes do not fill shape {got} of {dtype}")
    array = np.frombuffer(raw, dtype=wire_dtype).reshape(got).astype(dtype)
    if dtype == "float32" and not np.isfinite(array).all():
        raise WireError(RejectKind.CONTENT, f"{where}: non-finite value")
    return array


def array_shape(text: str) -> tuple[int, ...]:
    """The shape an encoded array declares (its text already matched the schema pattern)."""
    dims = text.split(_ARRAY_SEP, 2)[1]
    return tuple(int(d) for d in dims.split(_DIM_SEP)) if dims else ()


# -- the payloads -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Expectation:
    """What a receiver knows about the world it serves, to check payloads against."""

    env_id: str
    num_envs: int | None = None
    num_features: int | None = None
    state_lows: np.ndarray | None = None
    state_highs: np.ndarray | None = None

    def check_env(self, name: str, env_id: str, num_envs: int) -> None:
        if env_id != self.env_id:
            raise WireError(RejectKind.ENV_ID, f"{name}: unknown env id {env_id!r}, this node serves {self.env_id!r}")
        if self.num_envs is not None and num_envs != self.num_envs:
            raise WireError(RejectKind.BATCH_SIZE, f"{name}: batch of {num_envs} env copies, expected {self.num_envs}")

    def check_states(self, where: str, states: np.ndarray) -> None:
        if self.state_lows is None or self.state_highs is None:
            return
        bad = np.argwhere((states < self.state_lows) | (states > self.state_highs))
        if len(bad):
            row, col = (int(v) for v in bad[0])
            raise WireError(
                RejectKind.CONTENT,
                f"{where}[{row}][{col}]: value {int(states[row, col])} outside {int(self.state_lows[col])}..{int(self.state_highs[col])}",
            )


@dataclass(frozen=True)
class ActionBatch:
    """One action per env copy; ``seq`` is the transition batch it asks for."""

    seq: int
    env_id: str
    actions: np.ndarray

    NAME = "action_batch"

    def to_wire(self, codec: Codec) -> str:
        actions = np.asarray(self.actions, np.int32)
        check_actions(f"{self.NAME} field actions", actions)
        return codec.encode(self.NAME, {"seq": int(self.seq), "env_id": self.env_id, "actions": encode_array(actions)})

    @classmethod
    def from_wire(cls, codec: Codec, text: str, expect: Expectation) -> "ActionBatch":
        payload = codec.decode(cls.NAME, text)
        shape = array_shape(payload["actions"])
        expect.check_env(cls.NAME, payload["env_id"], shape[0] if len(shape) == 1 else -1)
        actions = decode_array(payload["actions"], f"{cls.NAME} field actions", "int32", (None,))
        check_actions(f"{cls.NAME} field actions", actions)
        return cls(int(payload["seq"]), payload["env_id"], actions.astype(np.int64))


def check_actions(where: str, actions: np.ndarray) -> None:
    """Every action a MiniGrid action; the error names the first bad one and its copy."""
    error = action_range_error(actions)
    if error is not None:
        raise WireError(RejectKind.CONTENT, f"{where}: {error}")


#: (field, dtype, shape-after-N) of the per-copy arrays of a transition batch; F = features.
_F = "F"
_TRANSITION_ARRAYS: tuple[tuple[str, str, tuple[Any, ...]], ...] = (
    ("prior_states", "int32", (_F,)),
    ("actions", "int32", ()),
    ("next_states", "int32", (_F,)),
    ("rewards", "float32", ()),
    ("terminated", "bool", ()),
    ("goal_reached", "bool", ()),
    ("truncated", "bool", ()),
    ("obs", "uint8", (None, None, 3)),
    ("episode_returns", "float32", ()),
    ("episode_lengths", "int32", ()),
    ("episode_index", "int64", ()),
    ("step_index", "int64", ()),
)


@dataclass(frozen=True)
class TransitionBatch:
    """One lockstep step of N copies as it travels; rows ``done_rows`` also carry
    ``terminal_obs``, and ``new_states`` / ``new_layouts`` (first state and static grid of the
    episode that starts there)."""

    seq: int
    session: str
    env_id: str
    novelty_injected: bool
    total_steps: int
    total_episodes: int
    prior_states: np.ndarray
    actions: np.ndarray
    next_states: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    goal_reached: np.ndarray
    truncated: np.ndarray
    obs: np.ndarray
    terminal_obs: np.ndarray
    new_states: np.ndarray
    new_layouts: np.ndarray
    episode_returns: np.ndarray
    episode_lengths: np.ndarray
    episode_index: np.ndarray
    step_index: np.ndarray

    NAME = "transition_batch"

    @property
    def num_envs(self) -> int:
        return int(self.actions.shape[0])

    @property
    def done(self) -> np.ndarray:
        return self.terminated | self.truncated

    @property
    def done_rows(self) -> np.ndarray:
        return np.flatnonzero(self.done)

    @classmethod
    def from_step(cls, step: Any, *, seq: int, session: str, env_id: str, total_steps: int, total_episodes: int,
                  new_states: np.ndarray, new_layouts: np.ndarray) -> "TransitionBatch":
        """Wrap a ``BatchStep``; ``new_states``/``new_layouts``: the done rows' new episodes."""
        done = np.asarray(step.terminated) | np.asarray(step.truncated)
        typed = {name: np.asarray(getattr(step, name)).astype(dtype, copy=False) for name, dtype, _ in _TRANSITION_ARRAYS}
        return cls(
            seq=seq, session=session, env_id=env_id, novelty_injected=bool(step.novelty_injected),
            total_steps=int(total_steps), total_episodes=int(total_episodes),
            terminal_obs=np.asarray(step.terminal_obs, dtype=np.uint8)[done],
            new_states=np.asarray(new_states, dtype=np.int32), new_layouts=np.asarray(new_layouts, dtype=np.uint8), **typed,
        )

    def to_wire(self, codec: Codec) -> str:
        payload: dict[str, Any] = {
            "seq": int(self.seq), "session": self.session, "env_id": self.env_id,
            "novelty_injected": bool(self.novelty_injected),
            "total_steps": int(self.total_steps), "total_episodes": int(self.total_episodes),
            "terminal_obs": encode_array(self.terminal_obs), "new_states": encode_array(self.new_states),
            "new_layouts": encode_array(self.new_layouts),
        }
        payload.update({name: encode_array(getattr(self, name)) for name, _, _ in _TRANSITION_ARRAYS})
        return codec.encode(self.NAME, payload)

    @classmethod
    def from_wire(cls, codec: Codec, text: str, expect: Expectation) -> "TransitionBatch":
        payload = codec.decode(cls.NAME, text)
        actions_shape = array_shape(payload["actions"])
        num_envs = actions_shape[0] if actions_shape else -1
        expect.check_env(cls.NAME, payload["env_id"], num_envs)
        arrays: dict[str, np.ndarray] = {}
        for name, dtype, tail in _TRANSITION_ARRAYS:
            shape = (num_envs,) + tuple(expect.num_features if t == _F else t for t in tail)
            arrays[name] = decode_array(payload[name], f"{cls.NAME} field {name}", dtype, shape)
        obs_shape = arrays["obs"].shape[1:]
        done_count = int(np.count_nonzero(arrays["terminated"] | arrays["truncated"]))
        terminal_obs = decode_array(payload["terminal_obs"], f"{cls.NAME} field terminal_obs", "uint8", (done_count,) + obs_shape)
        new_states = decode_array(payload["new_states"], f"{cls.NAME} field new_states", "int32", (done_count, arrays["prior_states"].shape[1]))
        new_layouts = decode_array(payload["new_layouts"], f"{cls.NAME} field new_layouts", "uint8", (done_count, None, None, 3))
        for name, states in (("prior_states", arrays["prior_states"]), ("next_states", arrays["next_states"]), ("new_states", new_states)):
            expect.check_states(f"{cls.NAME} field {name}", states)
        check_actions(f"{cls.NAME} field actions", arrays["actions"])
        if arrays["prior_states"].shape != arrays["next_states"].shape:
            raise WireError(RejectKind.CONTENT, f"{cls.NAME}: prior_states {arrays['prior_states'].shape} and next_states {arrays['next_states'].shape} differ")
        return cls(
            seq=int(payload["seq"]), session=payload["session"], env_id=payload["env_id"],
            novelty_injected=bool(payload["novelty_injected"]), total_steps=int(payload["total_steps"]),
            total_episodes=int(payload["total_episodes"]), terminal_obs=terminal_obs, new_states=new_states,
            new_layouts=new_layouts, **arrays,
        )


@dataclass(frozen=True)
class EnvReset:
    """Reply of env_node's reset service: all a driver needs to start acting."""

    seq: int
    session: str
    env_id: str
    feature_schema: dict[str, Any]
    max_steps: int
    agent_view_size: int
    see_through_walls: bool
    novelty_injected: bool
    total_steps: int
    total_episodes: int
    obs: np.ndarray
    states: np.ndarray
    layouts: np.ndarray

    NAME = "env_reset"

    @property
    def num_envs(self) -> int:
        return int(self.obs.shape[0])

    def to_wire(self, codec: Codec) -> str:
        return codec.encode(self.NAME, {
            "seq": int(self.seq), "session": self.session, "env_id": self.env_id, "num_envs": self.num_envs,
            "feature_schema": self.feature_schema, "max_steps": int(self.max_steps),
            "agent_view_size": int(self.agent_view_size), "see_through_walls": bool(self.see_through_walls),
            "novelty_injected": bool(self.novelty_injected), "total_steps": int(self.total_steps),
            "total_episodes": int(self.total_episodes), "obs": encode_array(self.obs.astype(np.uint8)),
            "states": encode_array(self.states.astype(np.int32)), "layouts": encode_array(self.layouts.astype(np.uint8)),
        })

    @classmethod
    def from_wire(cls, codec: Codec, text: str, expect: Expectation) -> "EnvReset":
        payload = codec.decode(cls.NAME, text)
        n = int(payload["num_envs"])
        expect.check_env(cls.NAME, payload["env_id"], n)
        return cls(
            seq=int(payload["seq"]), session=payload["session"], env_id=payload["env_id"],
            feature_schema=payload["feature_schema"], max_steps=int(payload["max_steps"]),
            agent_view_size=int(payload["agent_view_size"]), see_through_walls=bool(payload["see_through_walls"]),
            novelty_injected=bool(payload["novelty_injected"]), total_steps=int(payload["total_steps"]),
            total_episodes=int(payload["total_episodes"]),
            obs=decode_array(payload["obs"], f"{cls.NAME} field obs", "uint8", (n, None, None, 3)),
            states=decode_array(payload["states"], f"{cls.NAME} field states", "int32", (n, expect.num_features)),
            layouts=decode_array(payload["layouts"], f"{cls.NAME} field layouts", "uint8", (n, None, None, 3)),
        )
