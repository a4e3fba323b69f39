"""T-step samples in compact form, and flattening of nested NamedTuples of arrays.

Views stay small integer codes (AgentRecord); pairs are stored as the neighbour's record plus
relative positions. The flattening gives the replay and the wire format one list of named
arrays, without string-keyed dicts leaking into the learning code.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from poaql_dist.policies.features import AgentRecord


class EgoSamples(NamedTuple):
    """Egoistic T-step samples of agent i (for VDN: joint samples with an agent axis).

    obs: AgentRecord [S] (VDN: [S, N]) at t; action int8 [S] (VDN [S, N]) executed at t;
    ret float32 [S]: sum_{k<n} gamma^k R^{t+k} (individual or team reward);
    discount float32 [S]: gamma^n, 0 if the episode terminated within the window;
    next_obs: AgentRecord at t+n; next_action int8: bootstrap action at t+n.
    """

    obs: AgentRecord
    action: np.ndarray
    ret: np.ndarray
    discount: np.ndarray
    next_obs: AgentRecord
    next_action: np.ndarray


class AltSamples(NamedTuple):
    """Altruistic samples of a pair (i observes j at t, j moving at t).

    obs: AgentRecord [S] of j at t; relative int16 [S, 2] = pos_j - pos_i at t; action int8 [S]
    of i at t; ret float32 [S] of j's rewards; discount float32 [S]; next_obs: j at t+n;
    next_relative int16 [S, 2]; observed bool [S]: j still inside i's view at t+n (eq. 4) or not
    (eq. 5); next_action int8 [S]: A_i^{t+n} when observed, else A_j^{t+n}.
    """

    obs: AgentRecord
    relative: np.ndarray
    action: np.ndarray
    ret: np.ndarray
    discount: np.ndarray
    next_obs: AgentRecord
    next_relative: np.ndarray
    observed: np.ndarray
    next_action: np.ndarray


def flatten(tree: Any, prefix: str = "") -> list[tuple[str, np.ndarray]]:
    """Nested NamedTuples of arrays -> [(dotted name, array)], in field order."""
    out: list[tuple[str, np.ndarray]] = []
    for name, value in zip(tree._fields, tree, strict=True):
        key = f"{prefix}{name}"
        if hasattr(value, "_fields"):
            out.extend(flatten(value, key + "."))
        else:
            out.append((key, value))
    return out


def unflatten(kind: type, arrays: list[np.ndarray]) -> Any:
    """Inverse of `flatten` for a NamedTuple type whose fields are arrays or AgentRecords."""
    it = iter(arrays)

    def build(t: type) -> Any:
        values = []
        for name in t._fields:  # type: ignore[attr-defined]
            if name in _RECORD_FIELDS.get(t, ()):
                values.append(build(AgentRecord))
            else:
                values.append(next(it))
        return t(*values)

    return build(kind)


# Which fields of each sample type are nested AgentRecords.
_RECORD_FIELDS: dict[type, tuple[str, ...]] = {
    EgoSamples: ("obs", "next_obs"),
    AltSamples: ("obs", "next_obs"),
}


def concat(parts: list[Any]) -> Any:
    """Concatenate sample NamedTuples along the first axis."""
    kind = type(parts[0])
    flat = [flatten(p) for p in parts]
    arrays = [np.concatenate([f[k][1] for f in flat]) for k in range(len(flat[0]))]
    return unflatten(kind, arrays)


def take(samples: Any, index: np.ndarray) -> Any:
    return unflatten(type(samples), [a[index] for _, a in flatten(samples)])


def size(samples: Any) -> int:
    return int(samples.ret.shape[0])
