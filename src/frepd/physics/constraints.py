"""The constraints of a Model: groups of one kind in the generic PD form, keyframed attachment
targets, and the one table of constraint kinds that the model uploads and the solver launches
from."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import warp as wp


@dataclass
class ConstraintGroup:
    """Constraints of one kind in the generic form ``A_c S_c q = Σ_j x_{v_j} c_jᵀ``.

    ``vertices`` (M, n) int, ``coefficients`` (M, n, 3) unweighted c_j, ``weights`` (M,) PD
    weights (J per unit of the squared constraint norm). ``data`` holds what the kind's
    projection kernel needs (host arrays)."""

    kind: str
    vertices: np.ndarray
    coefficients: np.ndarray
    weights: np.ndarray
    data: dict = field(default_factory=dict)

    @property
    def count(self) -> int:
        """Number of constraints M in the group."""
        return len(self.weights)


@dataclass
class AttachmentTrack:
    """Keyframed targets of attachments ``[start, start+count)``: times (F,), targets (F, count, 3)."""

    start: int
    count: int
    times: np.ndarray
    targets: np.ndarray

    def at(self, time: float) -> np.ndarray:
        """Targets at ``time`` (s), piecewise linear, held constant outside the keyframes."""
        if len(self.times) == 1:
            return self.targets[0]
        k = int(np.clip(np.searchsorted(self.times, time) - 1, 0, len(self.times) - 2))
        t0, t1 = self.times[k], self.times[k + 1]
        a = float(np.clip((time - t0) / (t1 - t0), 0.0, 1.0))
        return (1 - a) * self.targets[k] + a * self.targets[k + 1]


@dataclass(frozen=True)
class ConstraintKind:
    """How one kind of constraint reaches the device and its projection kernel.

    ``arrays`` maps a device-array name to (host values from the group, Warp dtype or the name
    of a precision alias such as "Mat33"); ``weights`` is always uploaded. ``inputs`` lists the
    projection kernel's inputs in order: "q_start" (the step's start), "q" (the iterate: the move
    from it), "attachment_targets" (from the Control), a name of ``arrays`` or "weights", or the
    name of a constant of the constraints kernel module (``STRAIN``). The kernel's outputs are
    always (slots, energy, offsets).

    ``fused_with``: a kind whose constraints sit on the same elements and that ``fused_kernel``
    projects in the same launch (one G and one decomposition per element), when the model has
    both groups and every partner element is one of this group's ("fused_index", the partner's
    index per element or -1, is then uploaded with this group). ``fused_inputs`` are named as
    ``inputs``, "partner.<name>" naming the partner group's arrays; the fused kernel then takes
    (offset, slot offset) of this group, those of the partner, and (slots, energy)."""

    kernel: str
    arrays: dict[str, tuple[Callable[[ConstraintGroup], np.ndarray], object]]
    inputs: tuple[str, ...]
    fused_with: str | None = None
    fused_kernel: str | None = None
    fused_inputs: tuple[str, ...] = ()


def _tet_arrays() -> dict:
    return {"tets": (lambda g: g.vertices.astype(np.int32), wp.vec4i),
            "dm_inv": (lambda g: g.data["dm_inv"], "Mat33"),
            "limits": (lambda g: g.data["limits"], "Vec2")}


# The one table of constraint kinds: the model uploads and the solver launches from it.
CONSTRAINT_KINDS: dict[str, ConstraintKind] = {
    "strain": ConstraintKind("project_tets", _tet_arrays(),
                             ("q_start", "q", "tets", "dm_inv", "weights", "limits", "STRAIN"),
                             fused_with="volume", fused_kernel="project_strain_volume",
                             fused_inputs=("q_start", "q", "tets", "dm_inv", "weights", "limits", "fused_index",
                                           "partner.weights", "partner.limits")),
    "volume": ConstraintKind("project_tets", _tet_arrays(),
                             ("q_start", "q", "tets", "dm_inv", "weights", "limits", "VOLUME")),
    "membrane": ConstraintKind(
        "project_triangles",
        {"tris": (lambda g: g.vertices.astype(np.int32), wp.vec3i),
         "dm_inv": (lambda g: g.data["dm_inv"], "Mat22"),
         "limits": (lambda g: g.data["limits"], "Vec2")},
        ("q_start", "q", "tris", "dm_inv", "weights", "limits")),
    "bending": ConstraintKind(
        "project_hinges",
        {"hinges": (lambda g: g.vertices.astype(np.int32), wp.vec4i),
         "coefficients": (lambda g: g.coefficients[:, :, 0], "Vec4"),
         "rest": (lambda g: g.data["rest"], "Real")},
        ("q_start", "q", "hinges", "coefficients", "rest", "weights")),
    "attachment": ConstraintKind(
        "project_attachments",
        {"vertices": (lambda g: g.vertices[:, 0].astype(np.int32), wp.int32)},
        ("q_start", "q", "vertices", "attachment_targets", "weights")),
}
