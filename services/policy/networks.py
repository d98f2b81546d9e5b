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

Mode actions (``cones`` given, trained by :func:`services.policy.sac.mode_critic_loss` and :func:`~services.policy.sac.mode_actor_loss`): the
mode k is SAC's own discrete action, pi(k|s) = softmax l(s), beside a tanh-Gaussian over
the mode's own dimensions, and the twist is decoded inside the mode's feasible set, so
every action the actor can take is one the fuzzy layer drives as it is:

    a_k = M[k] * tanh(u_k) * c_k(tanh u_k),   u_k ~ N(m_k(s), sigma(s)),
    c_SM = (1, 1, min(1, k_SM |a_vx|)),  c_OM = (1, min(1, k_OM |a_vx|), 1),  c_LM = c_RM = 1,

with k_SM = vx_max / (R_min wz_max) (SM turns no tighter than R_min) and
k_OM = vx_max tan(delta_max) / vy_max (OM crabs no steeper than the steering limit), in
action units (:func:`mode_cones`). log pi(a_k|s, k) sums over the mode's dimensions only.

Critic: Q(s, a): (s, a) -> 512 -> 512 (ReLU) -> 1; SAC uses two (twin) and their
targets. Width and depth may differ from the actor's, and DroQ's regularisation (Hiraoka
et al. 2022, "Dropout Q-functions for doubly efficient reinforcement learning") puts
dropout and layer normalisation in every hidden layer, Linear -> Dropout(p) -> LayerNorm
-> ReLU, which keeps twin critics stable at update-to-data ratios up to 20. Critics are
never deployed.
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
from services.common.robot import RobotConfig

SIGMA_MIN = 1e-4
LOG2 = math.log(2.0)


class SparseDropout(nn.Module):
    """``nn.Dropout(p)``'s law, drawn sparsely: for DroQ's p = 0.01 torch's per-element
    Bernoulli draw was a fifth of a whole SAC update on the CPU.

    Each of the n elements is dropped independently with probability p exactly when the
    number dropped is k ~ Binomial(n, p) and the dropped set is a uniform k-subset; so
    draw k, then k distinct indices (about p n numbers instead of n), and scale the kept
    ones by 1 / (1 - p). Its generator is seeded from torch's, so ``torch.manual_seed``
    fixes it; :meth:`reseed` gives a copy (a target network) a stream of its own.
    """

    def __init__(self, p: float):
        super().__init__()
        if not 0.0 <= p < 1.0:
            raise ValueError(f"dropout probability must be in [0, 1), got {p}")
        self.p = p
        self.reseed()

    def reseed(self) -> None:
        self.rng = np.random.default_rng(int(torch.randint(0, 2**62, ())))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        n = x.numel()
        drop = self.rng.choice(n, int(self.rng.binomial(n, self.p)), replace=False, shuffle=False)
        mask = torch.ones(n, dtype=x.dtype)
        mask[torch.from_numpy(drop)] = 0.0
        return x * mask.view_as(x) * (1.0 / (1.0 - self.p))

    def extra_repr(self) -> str:
        return f"p={self.p}"


def mlp(inp: int, hidden: int, layers: int = 2, layernorm: bool = False, dropout: float = 0.0) -> nn.Sequential:
    """``layers`` hidden layers of ``hidden`` units: Linear [-> Dropout(dropout) if dropout > 0]
    [-> LayerNorm if layernorm] -> ReLU (DroQ's order)."""
    mods: list[nn.Module] = []
    for i in range(layers):
        mods.append(nn.Linear(inp if i == 0 else hidden, hidden))
        if dropout > 0:
            mods.append(SparseDropout(dropout))
        if layernorm:
            mods.append(nn.LayerNorm(hidden))
        mods.append(nn.ReLU())
    return nn.Sequential(*mods)


# What each motion mode drives of (vx, vy, wz), in Mode order (SM, OM, LM, RM).
MODE_MASKS = np.array([[1, 0, 1], [1, 1, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float32)
MODES = len(MODE_MASKS)  # a mode head has one head per motion mode
MODE_DIMS = MODE_MASKS.sum(axis=1)  # dimensions each mode drives: 2, 2, 1, 1


def mode_cones(robot: RobotConfig) -> tuple[float, float]:
    """(k_SM, k_OM) in action units: SM drives |wz| <= k_SM |vx| (no turn tighter than
    R_min), OM drives |vy| <= k_OM |vx| (no crab steeper than the steering limit)."""
    return (robot.vx_max / (robot.r_min * robot.wz_max),
            robot.vx_max * math.tan(robot.steer_limit) / robot.vy_max)


def mode_twist(a: torch.Tensor, k: torch.Tensor, cones: torch.Tensor) -> torch.Tensor:
    """Mode k's feasible twist (..., 3) from squashed values ``a`` (..., 3), k (...) an index:
    M[k] * a * c_k(a) (module docstring); differentiable in ``a``."""
    masks = torch.as_tensor(MODE_MASKS, dtype=a.dtype, device=a.device)[k]
    cone = torch.clamp(cones.to(a.dtype) * a[..., :1].abs(), max=1.0)  # (..., 2): SM's wz bound, OM's vy bound
    one = torch.ones_like(a[..., 0])
    sm, om = k == 0, k == 1
    scale = torch.stack([one, torch.where(om, cone[..., 1], one), torch.where(sm, cone[..., 0], one)], dim=-1)
    return masks * a * scale


def mode_clip_np(a: np.ndarray, k: np.ndarray, cones: tuple[float, float]) -> np.ndarray:
    """Twists (N, 3) in action units moved into their modes' feasible sets, k (N,): the mask,
    and |wz| (SM) or |vy| (OM) clipped to the cone bound :func:`mode_twist` can reach."""
    a = np.clip(np.asarray(a, dtype=np.float32), -1.0, 1.0) * MODE_MASKS[k]
    bound = np.minimum(np.asarray(cones, dtype=np.float32)[None, :] * np.abs(a[:, :1]), 1.0)  # (N, 2)
    a[:, 2] = np.where(k == 0, np.clip(a[:, 2], -bound[:, 0], bound[:, 0]), a[:, 2])
    a[:, 1] = np.where(k == 1, np.clip(a[:, 1], -bound[:, 1], bound[:, 1]), a[:, 1])
    return a


def mode_twist_np(a: np.ndarray, k, cones: tuple[float, float]) -> np.ndarray:
    """:func:`mode_twist` in numpy (the deployed path): ``a`` (3,) with k an int, or (N, 3)
    with k (N,) indices."""
    out = a * MODE_MASKS[k]
    if np.ndim(k) == 0:  # one state: plain branches, a few us cheaper than the masked form
        if k == 0:
            out[..., 2] *= np.minimum(cones[0] * np.abs(out[..., 0]), 1.0)
        elif k == 1:
            out[..., 1] *= np.minimum(cones[1] * np.abs(out[..., 0]), 1.0)
        return out
    c = np.minimum(np.asarray(cones, dtype=out.dtype) * np.abs(out[..., :1]), 1.0)
    out[..., 2] = np.where(k == 0, out[..., 2] * c[..., 0], out[..., 2])
    out[..., 1] = np.where(k == 1, out[..., 1] * c[..., 1], out[..., 1])
    return out


class Actor(nn.Module):
    """The tanh-Gaussian actor of a deployable policy: a plain twist (or wheel) actor
    (``modes`` 0) or one with the mode head (``modes`` 4, module docstring)."""

    cones: tuple[float, float] | None = None  # mode actions' (k_SM, k_OM) (None: the twist is not decoded)

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 512, modes: int = 0,
                 cones: tuple[float, float] | None = None):
        super().__init__()
        if modes not in (0, MODES) or (modes and act_dim != MODE_MASKS.shape[1]):
            raise ValueError(f"a mode head needs modes={MODES} and act_dim=3, got {modes}, {act_dim}")
        if cones is not None and not modes:
            raise ValueError("mode actions (cones) need the mode head (modes=4)")
        self.modes = modes
        self.cones = None if cones is None else (float(cones[0]), float(cones[1]))
        self.body = mlp(obs_dim, hidden)
        self.mean = nn.Linear(hidden, act_dim * max(modes, 1))
        self.std = nn.Linear(hidden, act_dim)
        if modes:
            self.mode = nn.Linear(hidden, modes)
            self.register_buffer("masks", torch.from_numpy(MODE_MASKS), persistent=False)
        if cones is not None:
            self.register_buffer("cone_k", torch.tensor(self.cones), persistent=False)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(pre-tanh mean, standard deviation); with a mode head, the committed mode's masked mean."""
        h = self.body(obs)
        std = F.softplus(self.std(h)) + SIGMA_MIN
        if not self.modes:
            return self.mean(h), std
        means, logits = self._heads(h, obs)
        k = logits.argmax(-1)
        return means.gather(-2, k[..., None, None].expand(*k.shape, 1, means.shape[-1])).squeeze(-2), std

    def _heads(self, h: torch.Tensor, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(masked means, logits) from the body's features ``h`` (``obs``: for a subclass's heads)."""
        return self.mean(h).unflatten(-1, (self.modes, -1)) * self.masks, self.mode(h)

    def shape_meta(self) -> dict:
        """The policy.json keys that give this actor's shape beyond (obs, act, hidden): the
        mode head (what Policy.load reads back)."""
        meta: dict = {"modes": self.modes}
        if self.cones is not None:
            meta["mode_cones"] = list(self.cones)
        return meta

    def heads(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mode head: (masked pre-tanh means (..., modes, 3), mode logits (..., modes))."""
        if not self.modes:
            raise ValueError("this actor has no mode head")
        return self._heads(self.body(obs), obs)

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised squashed sample a in (-1, 1) and its log-probability (B,)."""
        mu, std = self(obs)
        u = mu + std * torch.randn_like(mu)
        return squash(u, mu, std)

    def sample_modes(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Mode actions: for every mode k a reparameterised feasible twist a_k (B, modes, 3),
        log pi(a_k|s, k) over the mode's own dimensions (B, modes), and log pi(k|s) (B, modes)."""
        if self.cones is None:
            raise ValueError("this actor has no mode actions (cones)")
        h = self.body(obs)
        std = (F.softplus(self.std(h)) + SIGMA_MIN).unsqueeze(-2).expand(*h.shape[:-1], self.modes, -1)
        means, logits = self._heads(h, obs)
        u = means + std * torch.randn_like(means)
        log_n = -0.5 * ((u - means) / std) ** 2 - torch.log(std) - 0.5 * math.log(2 * math.pi)
        log_det = 2.0 * (LOG2 - u - F.softplus(-2.0 * u))
        logp = ((log_n - log_det) * self.masks).sum(-1)
        k = torch.arange(self.modes).expand(*h.shape[:-1], -1)
        return mode_twist(torch.tanh(u), k, self.cone_k), logp, F.log_softmax(logits, -1)

    @torch.no_grad()
    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        a = torch.tanh(self(obs)[0])
        if self.cones is None:
            return a
        return mode_twist(a, self.heads(obs)[1].argmax(-1), self.cone_k)


def squash(u: torch.Tensor, mu: torch.Tensor, std: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """tanh squashing of u ~ N(mu, std) with the log-probability correction."""
    log_n = -0.5 * ((u - mu) / std) ** 2 - torch.log(std) - 0.5 * math.log(2 * math.pi)
    log_det = 2.0 * (LOG2 - u - F.softplus(-2.0 * u))
    return torch.tanh(u), (log_n - log_det).sum(-1)


class Critic(nn.Module):
    """Q(s, a) -> (B,): ``layers`` hidden layers of ``hidden`` units, each with DroQ's dropout
    and LayerNorm when asked (none by default: the method's critic)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 512, layers: int = 2, layernorm: bool = False,
                 dropout: float = 0.0):
        super().__init__()
        self.body = mlp(obs_dim + act_dim, hidden, layers, layernorm, dropout)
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

            self._net = _NumpyActor(body=np_layers(a.body), mean=np_layers([a.mean])[0],
                                    mode=np_layers([a.mode])[0] if a.modes else None,
                                    masks=MODE_MASKS if a.modes else None, cones=a.cones)
        return self._net

    @classmethod
    def actor_for(cls, meta: dict) -> Actor:
        """The (untrained) actor a policy.json describes; ValueError for a shape no deployable
        policy has (the imitation experiments' residual mean or mode body)."""
        extra = sorted(k for k, inert in (("residual", None), ("mode_hidden", 0)) if meta.get(k, inert) != inert)
        if extra:
            raise ValueError(f"{', '.join(extra)}: an experiment's actor shape, not a deployable policy's")
        cones = meta.get("mode_cones")
        return Actor(int(meta["obs_dim"]), int(meta["act_dim"]), int(meta.get("hidden", 512)), int(meta.get("modes", 0)),
                     None if cones is None else (float(cones[0]), float(cones[1])))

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
            actor = cls.actor_for(meta)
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

    def observation(self, obs: np.ndarray) -> np.ndarray:
        """``obs`` as float32, checked: finite, with the policy's state length (ValueError)."""
        x = np.asarray(obs, dtype=np.float32)
        if x.shape[-1] != self.obs_dim or not np.isfinite(x).all():
            raise ValueError(f"observation must be finite with {self.obs_dim} values, got shape {x.shape}")
        return x

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic action for one (41,) or a batch (N, 41) of observations."""
        x = self.observation(obs)
        net = self._numpy()
        h = _relu_layers(x, net.body)
        mean = h @ net.mean[0] + net.mean[1]
        if net.mode is None:
            return np.tanh(mean)
        logits = h @ net.mode[0] + net.mode[1]
        if x.ndim == 1:  # the deployed case: plain indexing, take_along_axis costs ~20 us here
            k = int(logits.argmax())
            a = np.tanh(mean[3 * k:3 * k + 3] * net.masks[k])
            return a if net.cones is None else mode_twist_np(a, k, net.cones)
        k = np.argmax(logits, axis=-1)
        means = mean.reshape(*mean.shape[:-1], len(net.masks), -1) * net.masks
        a = np.tanh(np.take_along_axis(means, k[..., None, None], axis=-2)[..., 0, :])
        return a if net.cones is None else mode_twist_np(a, k, net.cones)


class _NumpyActor(NamedTuple):
    """A deployed actor's layers, (W^T, b) each, and its shape."""

    body: list[tuple[np.ndarray, np.ndarray]]
    mean: tuple[np.ndarray, np.ndarray]
    mode: tuple[np.ndarray, np.ndarray] | None  # None: no mode head
    masks: np.ndarray | None  # (modes, 3) what each mode drives (None: no mode head)
    cones: tuple[float, float] | None = None  # mode actions' (k_SM, k_OM) (None: masks only)


def _relu_layers(x: np.ndarray, layers: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """x through (W^T, b) layers, each followed by a ReLU."""
    for w, b in layers:
        x = np.maximum(x @ w + b, 0.0)
    return x
