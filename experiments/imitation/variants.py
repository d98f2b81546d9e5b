"""Actor shapes the imitation line tried and did not ship (the deployable actor has none).

:class:`services.policy.networks.Actor` is the plain actor or the 4-mode head. These
variants extend it, for ``python -m experiments.imitation clone`` (``--signed-head``,
``--residual``, ``--mode-hidden``); what each reached is in LOG.md:

Signed mode head (``modes`` = 8): within one mode the fuzzy layer can still be asked for
two opposite things in near-identical states, "slide left round the pillar" and "slide
right", and a regression averages them into "straight on". The signed head splits each
mode by the sign of what it steers with (``HEAD_SIGN``: wz for SM and RM, vy for OM and
LM), heads [SM-, SM+, OM-, OM+, LM-, LM+, RM-, RM+], head k driving mode k // 2 with
M[k // 2]; the commitment k* = argmax l(s) then picks the side as well as the mode.

Residual mean (``residual`` = the state index of the measured body twist v over the
limits): DWA picks its twist inside a one-period window around v, so most of its labels
are v plus a small change. The residual actor starts from "keep the measured twist" and
learns only the change, in pre-tanh space,

    m_k(s) = M_k (f_k(s) + atanh(clip(v, -c, c))),   c = 0.99,

so tanh(m_k(s)) = M_k v where f_k(s) = 0; everything downstream of m(s) is unchanged.

Mode body (``mode_hidden`` > 0): the logits get their own s -> h -> h (ReLU) MLP instead
of sharing the means' body, so the mode cross-entropy and the twist regression no longer
trade against each other through shared weights.

A policy directory of such an actor loads with :func:`load_policy` (the product's
``Policy.load`` refuses it) and drives the evaluation as the registered driver
``variant`` (``EvalConfig(driver="variant")``: the policy in ``EvalConfig.policy``,
through the shield if asked), which is how DAgger and the selection drive every clone.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from services.evaluate import proposed_planner, register_driver
from services.policy.networks import MODE_MASKS, Actor, Policy, mlp

# The twist component each mode steers with, whose sign splits it in a signed (8) head.
HEAD_SIGN = np.array([2, 1, 1, 2])
HEAD_COUNTS = (4, 8)  # a mode head: one head per mode, or per mode and sign
RESIDUAL_CLIP = 0.99  # |v| bound before atanh: atanh(0.99) = 2.65 keeps the base finite


def head_masks(heads: int) -> np.ndarray:
    """(heads, 3): what each head's mode drives, M[k // (heads / 4)]."""
    if heads not in HEAD_COUNTS:
        raise ValueError(f"a mode head has {' or '.join(map(str, HEAD_COUNTS))} heads, got {heads}")
    return np.repeat(MODE_MASKS, heads // len(MODE_MASKS), axis=0)


def head_of(twists: np.ndarray, modes: np.ndarray, heads: int) -> np.ndarray:
    """(N,) head of each twist (N, 3) in its motion mode (N,): the mode, or for 8 heads
    2 mode + [the mode's steering component >= 0]."""
    modes = np.asarray(modes, dtype=np.int64)
    if heads == len(MODE_MASKS):
        return modes
    head_masks(heads)  # refuses a count it does not know
    lateral = np.take_along_axis(np.asarray(twists), HEAD_SIGN[modes][:, None], axis=1)[:, 0]
    return 2 * modes + (lateral >= 0)


class VariantActor(Actor):
    """:class:`Actor` with a signed head, a residual mean or a mode body (module docstring)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 512, modes: int = 0,
                 residual: int | None = None, mode_hidden: int = 0):
        # Actor's layers are built here in the order Actor built them when it held these
        # variants (body, mean, std, mode body, mode), so a seeded variant starts where the
        # log's runs started; hence nn.Module's __init__, not Actor's, which refuses them.
        nn.Module.__init__(self)
        if modes not in (0, *HEAD_COUNTS) or (modes and act_dim != MODE_MASKS.shape[1]):
            raise ValueError(f"a mode head needs modes=4 (or 8, signed) and act_dim=3, got {modes}, {act_dim}")
        if residual is not None and not 0 <= residual <= obs_dim - act_dim:
            raise ValueError(f"residual: the measured twist's index must leave {act_dim} values in a "
                             f"{obs_dim}-value state, got {residual}")
        if mode_hidden < 0 or (mode_hidden and not modes):
            raise ValueError(f"mode_hidden (>= 0, got {mode_hidden}) gives the mode logits their own body: "
                             "it needs a mode head (modes=4 or 8)")
        self.modes, self.residual, self.mode_hidden = modes, residual, mode_hidden
        self.body = mlp(obs_dim, hidden)
        self.mean = nn.Linear(hidden, act_dim * max(modes, 1))
        self.std = nn.Linear(hidden, act_dim)
        if modes:
            if mode_hidden:
                self.mode_body = mlp(obs_dim, mode_hidden)
            self.mode = nn.Linear(mode_hidden or hidden, modes)
            self.register_buffer("masks", torch.from_numpy(head_masks(modes)), persistent=False)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, std = super().forward(obs)  # a mode head's base is added in _heads
        return (mu if self.modes else mu + self._base(obs)), std

    def _base(self, obs: torch.Tensor) -> torch.Tensor | float:
        """Pre-tanh "keep the measured twist", atanh(clip(v, -c, c)), of a residual actor (else 0)."""
        if self.residual is None:
            return 0.0
        v = obs[..., self.residual:self.residual + self.std.out_features]
        return torch.atanh(v.clamp(-RESIDUAL_CLIP, RESIDUAL_CLIP))

    def _heads(self, h: torch.Tensor, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        base = self._base(obs)
        base = base[..., None, :] if torch.is_tensor(base) else base
        means = (self.mean(h).unflatten(-1, (self.modes, -1)) + base) * self.masks
        return means, self.mode(self.mode_body(obs) if self.mode_hidden else h)

    def shape_meta(self) -> dict:
        meta = super().shape_meta()
        if self.residual is not None:
            meta["residual"] = self.residual
        if self.mode_hidden:
            meta["mode_hidden"] = self.mode_hidden
        return meta


class VariantPolicy(Policy):
    """A deployed :class:`VariantActor`; acts through torch (the product's numpy path knows
    only the product's shapes)."""

    @classmethod
    def actor_for(cls, meta: dict) -> VariantActor:
        residual = meta.get("residual")
        return VariantActor(int(meta["obs_dim"]), int(meta["act_dim"]), int(meta.get("hidden", 512)),
                            int(meta.get("modes", 0)), None if residual is None else int(residual),
                            int(meta.get("mode_hidden", 0)))

    def act(self, obs: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(self.observation(obs))
        return self.actor.deterministic(x).numpy()


def is_variant(meta: dict) -> bool:
    """Whether a policy.json describes a variant (a shape the product's Policy refuses)."""
    return meta.get("residual") is not None or bool(meta.get("mode_hidden", 0)) or int(meta.get("modes", 0)) == 8


def load_policy(path: str | Path) -> Policy:
    """The policy in ``path``: the product's :class:`Policy` for its shapes, else a
    :class:`VariantPolicy` (PolicyError when unreadable)."""
    meta_file = (Path(path) / "policy.json") if Path(path).is_dir() else Path(path).with_suffix(".json")
    try:
        variant = is_variant(json.loads(meta_file.read_text()))
    except (OSError, ValueError):  # missing or not JSON: Policy.load names what is wrong
        variant = False
    return (VariantPolicy if variant else Policy).load(path)


def _variant_driver(cfg, robot):
    """EvalConfig(driver="variant"): the policy in cfg.policy, any shape, through cfg.shield."""
    return proposed_planner(cfg, robot, load_policy(cfg.policy))


register_driver("variant", _variant_driver)

