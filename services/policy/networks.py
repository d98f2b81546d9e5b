"""SAC networks and the deployable policy (no training code needed to run it).

Actor: s -> 512 -> 512 (ReLU) -> mean m(s) and standard deviation
sigma(s) = softplus(.) + sigma_min; a sampled action is squashed,

    u ~ N(m, sigma),   a = tanh(u),
    log pi(a|s) = log N(u; m, sigma) - sum_i log(1 - tanh(u_i)^2),

with log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)) for numerical stability.
The deterministic deployment action is tanh(m(s)).

Mode head (``modes`` = 4, optional): the fuzzy layer drives a twist in one motion mode
(SM drops vy, OM drops wz, LM keeps only vy, RM only wz), and a regression on DWA's
twists averages across them: between "turn in SM" and "slide in OM" it lands on a
blend the fuzzy layer then drives as a slide. The head gives each mode k its own mean
m_k(s) and logits l(s); the actor commits to k* = argmax_k l_k(s) and zeroes what that
mode cannot drive,

    m(s) = M[k*] * m_k*(s),   M = [[1,0,1], [1,1,0], [0,1,0], [0,0,1]]  (SM, OM, LM, RM),

so SAC's sampling, squashing and losses above stay as they are around m(s).

Signed mode head (``modes`` = 8): within one mode the fuzzy layer can still be asked for
two opposite things in near-identical states, "slide left round the pillar" and "slide
right", and a regression averages them into "straight on". The signed head splits each
mode by the sign of what it steers with (``HEAD_SIGN``: wz for SM and RM, vy for OM and
LM), heads [SM-, SM+, OM-, OM+, LM-, LM+, RM-, RM+], head k driving mode k // 2 with
M[k // 2]; the commitment k* = argmax l(s) then picks the side as well as the mode.

Residual mean (``residual`` = the state index of the measured body twist v over the
limits, optional): DWA picks its twist inside a one-period window around v, so most of
its labels are v plus a small change. The residual actor starts from "keep the measured
twist" and learns only the change, in pre-tanh space,

    m_k(s) = M_k (f_k(s) + atanh(clip(v, -c, c))),   c = 0.99,

so tanh(m_k(s)) = M_k v where f_k(s) = 0; everything downstream of m(s) is unchanged.

Mode body (``mode_hidden`` > 0, optional): the logits get their own s -> h -> h (ReLU) MLP
instead of sharing the means' body, so the mode cross-entropy and the twist regression
no longer trade against each other through shared weights.

Critic: Q(s, a): (s, a) -> 512 -> 512 (ReLU) -> 1; SAC uses two (twin) and their
targets.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from services.common import atomic

SIGMA_MIN = 1e-4
LOG2 = math.log(2.0)
RESIDUAL_CLIP = 0.99  # |v| bound before atanh: atanh(0.99) = 2.65 keeps the base finite


def mlp(inp: int, hidden: int, layers: int = 2) -> nn.Sequential:
    mods: list[nn.Module] = []
    for i in range(layers):
        mods += [nn.Linear(inp if i == 0 else hidden, hidden), nn.ReLU()]
    return nn.Sequential(*mods)


# What each motion mode drives of (vx, vy, wz), in Mode order (SM, OM, LM, RM).
MODE_MASKS = np.array([[1, 0, 1], [1, 1, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float32)
# The twist component each mode steers with, whose sign splits it in a signed (8) head.
HEAD_SIGN = np.array([2, 1, 1, 2])
HEAD_COUNTS = (4, 8)  # a mode head: one head per mode, or per mode and sign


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


class Actor(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 512, modes: int = 0,
                 residual: int | None = None, mode_hidden: int = 0):
        super().__init__()
        if modes not in (0, *HEAD_COUNTS) or (modes and act_dim != MODE_MASKS.shape[1]):
            raise ValueError(f"a mode head needs modes=4 (or 8, signed) and act_dim=3, got {modes}, {act_dim}")
        if residual is not None and not 0 <= residual <= obs_dim - act_dim:
            raise ValueError(f"residual: the measured twist's index must leave {act_dim} values in a "
                             f"{obs_dim}-value state, got {residual}")
        if mode_hidden < 0 or (mode_hidden and not modes):
            raise ValueError(f"mode_hidden (>= 0, got {mode_hidden}) gives the mode logits their own body: "
                             "it needs a mode head (modes=4 or 8)")
        self.modes = modes
        self.residual = residual
        self.mode_hidden = mode_hidden
        self.body = mlp(obs_dim, hidden)
        self.mean = nn.Linear(hidden, act_dim * max(modes, 1))
        self.std = nn.Linear(hidden, act_dim)
        if modes:
            if mode_hidden:
                self.mode_body = mlp(obs_dim, mode_hidden)
            self.mode = nn.Linear(mode_hidden or hidden, modes)
            self.register_buffer("masks", torch.from_numpy(head_masks(modes)), persistent=False)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(pre-tanh mean, standard deviation); with a mode head, the committed mode's masked mean."""
        h = self.body(obs)
        std = F.softplus(self.std(h)) + SIGMA_MIN
        if not self.modes:
            return self.mean(h) + self._base(obs), std
        means, logits = self._heads(h, obs)
        k = logits.argmax(-1)
        return means.gather(-2, k[..., None, None].expand(*k.shape, 1, means.shape[-1])).squeeze(-2), std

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
        """The policy.json keys that give this actor's shape beyond (obs, act, hidden): the
        mode head, and the residual and mode body where set (what Policy.load reads back)."""
        meta: dict = {"modes": self.modes}
        if self.residual is not None:
            meta["residual"] = self.residual
        if self.mode_hidden:
            meta["mode_hidden"] = self.mode_hidden
        return meta

    def heads(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mode head: (masked pre-tanh means (..., heads, 3), head logits (..., heads))."""
        if not self.modes:
            raise ValueError("this actor has no mode head")
        return self._heads(self.body(obs), obs)

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised squashed sample a in (-1, 1) and its log-probability (B,)."""
        mu, std = self(obs)
        u = mu + std * torch.randn_like(mu)
        return squash(u, mu, std)

    @torch.no_grad()
    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self(obs)[0])


def squash(u: torch.Tensor, mu: torch.Tensor, std: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """tanh squashing of u ~ N(mu, std) with the log-probability correction."""
    log_n = -0.5 * ((u - mu) / std) ** 2 - torch.log(std) - 0.5 * math.log(2 * math.pi)
    log_det = 2.0 * (LOG2 - u - F.softplus(-2.0 * u))
    return torch.tanh(u), (log_n - log_det).sum(-1)


class Critic(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 512):
        super().__init__()
        self.body = mlp(obs_dim + act_dim, hidden)
        self.out = nn.Linear(hidden, 1)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.out(self.body(torch.cat([obs, act], dim=-1))).squeeze(-1)


class PolicyError(RuntimeError):
    """A policy checkpoint is missing, corrupt or does not fit."""


class Policy:
    """Deterministic deployed actor: observation (41,) -> action in [-1, 1]^A.

    Loads ``policy.pt`` (the actor's state dict) and ``policy.json`` (its shape and
    action mode) from a directory, runs on the CPU with torch's inference mode.
    """

    def __init__(self, actor: Actor, meta: dict):
        self.actor = actor.eval()
        self.meta = meta
        self.action_mode = meta.get("action_mode", "hierarchical")
        self.obs_dim = int(meta["obs_dim"])
        self._net: _NumpyActor | None = None

    def _numpy(self) -> "_NumpyActor":
        """The actor's layers as float32 numpy (W^T, b): one observation through three small
        matmuls costs tens of microseconds, torch's dispatch alone more. Built once, with the
        actor's shape read into plain fields (an nn.Module attribute costs about a microsecond)."""
        if self._net is None:
            a = self.actor

            def np_layers(mods) -> list[tuple[np.ndarray, np.ndarray]]:
                return [(m.weight.detach().numpy().T.copy(), m.bias.detach().numpy().copy())
                        for m in mods if isinstance(m, nn.Linear)]

            n_act = a.std.out_features
            self._net = _NumpyActor(
                body=np_layers(a.body), mean=np_layers([a.mean])[0],
                mode_body=np_layers(a.mode_body) if a.mode_hidden else [],
                mode=np_layers([a.mode])[0] if a.modes else None,
                residual=None if a.residual is None else slice(a.residual, a.residual + n_act),
                masks=head_masks(a.modes) if a.modes else None)
        return self._net

    @classmethod
    def load(cls, path: str | Path) -> "Policy":
        path = Path(path)
        pt = path / "policy.pt" if path.is_dir() else path
        meta_file = pt.with_suffix(".json")
        if not pt.is_file():
            raise PolicyError(f"{pt}: policy checkpoint not found")
        if not meta_file.is_file():
            raise PolicyError(f"{meta_file}: policy metadata not found")
        try:
            meta = json.loads(meta_file.read_text())
            residual = meta.get("residual")
            actor = Actor(int(meta["obs_dim"]), int(meta["act_dim"]), int(meta.get("hidden", 512)),
                          int(meta.get("modes", 0)), None if residual is None else int(residual),
                          int(meta.get("mode_hidden", 0)))
            state = torch.load(pt, map_location="cpu", weights_only=True)
            actor.load_state_dict(state)
        except (json.JSONDecodeError, KeyError, ValueError) as exc:
            raise PolicyError(f"{meta_file}: bad policy metadata: {exc}") from exc
        except Exception as exc:  # torch raises many types on corrupt files
            raise PolicyError(f"{pt}: corrupt policy checkpoint: {type(exc).__name__}: {exc}") from exc
        return cls(actor, meta)

    def save(self, directory: str | Path) -> Path:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        meta = json.dumps(self.meta, indent=2)  # first: a bad meta must not leave a new .pt beside the old .json
        with atomic.atomic_path(directory / "policy.pt") as tmp:  # a deployed policy is never half a file
            torch.save(self.actor.state_dict(), tmp)
        atomic.write_text(directory / "policy.json", meta)
        return directory / "policy.pt"

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic action for one (41,) or a batch (N, 41) of observations."""
        x = np.asarray(obs, dtype=np.float32)
        if x.shape[-1] != self.obs_dim or not np.isfinite(x).all():
            raise ValueError(f"observation must be finite with {self.obs_dim} values, got shape {x.shape}")
        net = self._numpy()
        h = _relu_layers(x, net.body)
        mean = h @ net.mean[0] + net.mean[1]
        if net.residual is not None:  # the pre-tanh "keep the measured twist"
            mean = mean + np.tile(np.arctanh(np.clip(x[..., net.residual], -RESIDUAL_CLIP, RESIDUAL_CLIP)),
                                  1 if net.masks is None else len(net.masks))
        if net.mode is None:
            return np.tanh(mean)
        g = _relu_layers(x, net.mode_body) if net.mode_body else h
        logits = g @ net.mode[0] + net.mode[1]
        if x.ndim == 1:  # the deployed case: plain indexing, take_along_axis costs ~20 us here
            k = int(logits.argmax())
            return np.tanh(mean[3 * k:3 * k + 3] * net.masks[k])
        k = np.argmax(logits, axis=-1)
        means = mean.reshape(*mean.shape[:-1], len(net.masks), -1) * net.masks
        return np.tanh(np.take_along_axis(means, k[..., None, None], axis=-2)[..., 0, :])


class _NumpyActor(NamedTuple):
    """A deployed actor's layers, (W^T, b) each, and its shape."""

    body: list[tuple[np.ndarray, np.ndarray]]
    mean: tuple[np.ndarray, np.ndarray]
    mode_body: list[tuple[np.ndarray, np.ndarray]]  # empty: the logits share the body
    mode: tuple[np.ndarray, np.ndarray] | None  # None: no mode head
    residual: slice | None  # where the measured twist sits in the state (None: not residual)
    masks: np.ndarray | None  # (heads, 3) what each head drives (None: no mode head)


def _relu_layers(x: np.ndarray, layers: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """x through (W^T, b) layers, each followed by a ReLU."""
    for w, b in layers:
        x = np.maximum(x @ w + b, 0.0)
    return x
