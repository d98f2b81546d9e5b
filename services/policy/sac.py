"""Soft Actor-Critic (Haarnoja et al. 2018, with automatic entropy tuning), as the method uses it.

For a batch (s, a, R, s', done, discount) and temperature alpha = exp(log_alpha):

    y      = R + discount (1 - done) [ min_j Q'_j(s', a') - alpha log pi(a'|s') ],  a' ~ pi(.|s')
    L_Q    = sum_j mean (Q_j(s, a) - y)^2
    L_pi   = mean [ alpha log pi(a~|s) - min_j Q_j(s, a~) ],                 a~ ~ pi(.|s)
    L_alpha = mean [ -log_alpha (log pi(a~|s) + H_target) ],  H_target = -dim(A)
    Q'_j  <- tau Q_j + (1 - tau) Q'_j

A transition is one step (R = r, discount = gamma: the method's) or, with ``n_step`` > 1,
an n-step return from :class:`NStep`: R = sum_{k<m} gamma^k r_{t+k}, s' = s_{t+m},
discount = gamma^m, with m = n or fewer where the episode ended first.

The critics may be wider, deeper or DroQ-regularised (Hiraoka et al. 2022: dropout and
LayerNorm in every hidden layer, :class:`services.policy.networks.Critic`) for high
update-to-data ratios; the actor is the deployed network and stays as it is.

Optionally (fine-tuning a cloned actor, ``SAC.prior``) the actor loss also keeps the
deterministic action near a frozen prior actor's, scaled by the critic's magnitude as
in TD3+BC (Fujimoto & Gu 2021) so the weight w means the same whatever the reward scale:

    L_pi  += w |mean Q(s, a)| . mean |tanh m(s) - tanh m_prior(s)|^2   (Q of the batch, no gradient)

Mode actions (``mode_actions``, hybrid SAC after Delalleau et al. 2019, "Discrete and
continuous action representation for practical RL in video games"): the actor also picks
the motion mode k, a discrete action with its own soft-Q and entropy, and a feasible twist
a_k inside it (:meth:`services.policy.networks.Actor.sample_modes`). The critics see
(s, a, onehot k); with p_k = pi(k|s), both expectations over the 4 modes are exact:

    y      = R + discount (1 - done) sum_k p'_k [ min_j Q'_j(s', a'_k, k) - alpha log pi(a'_k|s', k) - beta log p'_k ]
    L_pi   = mean sum_k p_k [ beta log p_k + alpha log pi(a~_k|s, k) - min_j Q_j(s, a~_k, k) ]
    L_alpha = mean [ -log_alpha (sum_k p_k log pi(a~_k|s, k) - sum_k p_k dim_k) ]   (H_target = -dim of the mode)
    L_beta  = mean [ -log_beta (sum_k p_k log p_k + H_mode) ]

Every hyperparameter lives in :class:`SACConfig` with the method's defaults.
"""

from __future__ import annotations

import copy
from collections import deque
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from services.policy.networks import MODE_DIMS, MODES, Actor, Critic, SparseDropout


@dataclass
class SACConfig:
    hidden: int = 512  # units in each of the actor's 2 hidden layers (and the critics', unless critic_hidden)
    gamma: float = 0.99  # discount
    tau: float = 0.005  # target smoothing coefficient
    lr_actor: float = 3e-4  # actor learning rate
    lr_critic: float = 3e-4  # critic learning rate
    lr_alpha: float = 3e-4  # temperature learning rate
    batch_size: int = 128  # minibatch size
    buffer_size: int = 500_000  # replay capacity (preallocated)
    init_alpha: float = 0.2  # initial entropy temperature
    autotune: bool = True  # automatic entropy tuning
    modes: int = 0  # the actor's motion-mode head (networks.Actor): 4, or 0 for the method's plain actor
    n_step: int = 1  # rewards summed before the target bootstraps (NStep); 1: the method's one-step target
    critic_hidden: int | None = None  # units in each critic hidden layer (None: hidden, the actor's)
    critic_layers: int = 2  # hidden layers of each critic
    critic_layernorm: bool = False  # LayerNorm in each critic hidden layer (DroQ)
    critic_dropout: float = 0.0  # dropout probability in each critic hidden layer (DroQ: 0.01; 0 = none)
    mode_actions: bool = False  # the actor picks the motion mode too, by its own soft-Q (hybrid SAC; needs modes=4)
    mode_entropy: float = 0.5  # [nats] target entropy of the mode choice (log 4 = 1.39 is uniform)

    def to_dict(self) -> dict:
        return asdict(self)


class NStep:
    """n-step transitions from N parallel envs: one window of up to n pending steps per env.

    The step taken at t leaves the window as

        (s_t, a_t, R = sum_{k<m} gamma^k r_{t+k}, s_{t+m}, done = terminated at t+m, discount = gamma^m)

    with m = n once the window holds n steps; when an episode ends (terminated or
    truncated) every step still in its window leaves with the m it has, bootstrapping from
    the episode's last observation: done = 1 after a termination (no bootstrap), 0 after a
    truncation (the time limit is not the task's end). n = 1 gives the one-step transitions
    (s, a, r, s', terminated, gamma) in env order.
    """

    def __init__(self, envs: int, obs_dim: int, act_dim: int, n: int, gamma: float):
        if n < 1:
            raise ValueError(f"n-step returns need n >= 1, got {n}")
        self.n, self.gamma = n, gamma
        self.obs = np.zeros((envs, n, obs_dim), dtype=np.float32)  # window slot 0: the oldest pending step
        self.act = np.zeros((envs, n, act_dim), dtype=np.float32)
        self.rew = np.zeros((envs, n))
        self.count = np.zeros(envs, dtype=int)  # steps pending per env
        lag = np.arange(n)[None, :] - np.arange(n)[:, None]  # [j, k]: k - j
        self.weights = np.where(lag >= 0, gamma ** lag.clip(min=0), 0.0)  # [j, k]: gamma^(k-j) for k >= j

    def step(self, obs: np.ndarray, act: np.ndarray, rew: np.ndarray, next_obs: np.ndarray, terminated: np.ndarray,
             truncated: np.ndarray) -> tuple[np.ndarray, ...]:
        """One vectorised step, (N, .) each (``next_obs``: the finished episode's last observation
        where done); the transitions it completes, (obs, act, R, next_obs, done, discount), by env
        then by time."""
        return self.step_by_env(obs, act, rew, next_obs, terminated, truncated)[1]

    def step_by_env(self, obs: np.ndarray, act: np.ndarray, rew: np.ndarray, next_obs: np.ndarray,
                    terminated: np.ndarray, truncated: np.ndarray) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
        """:meth:`step`, with the env each transition came from: (env (M,), transitions)."""
        rows = np.arange(len(rew))
        self.obs[rows, self.count], self.act[rows, self.count], self.rew[rows, self.count] = obs, act, rew
        self.count += 1
        held = np.arange(self.n)[None, :] < self.count[:, None]  # [i, j]: env i holds a step in slot j
        ended = np.asarray(terminated | truncated, dtype=bool)
        full = self.count == self.n
        emit = held & ended[:, None]  # an episode's end: every held step leaves
        emit[:, 0] |= full  # a full window: its oldest step leaves
        env, slot = np.nonzero(emit)  # by env, then by time
        ret = np.where(held, self.rew, 0.0) @ self.weights.T  # [i, j] = sum_{j <= k < count_i} gamma^(k-j) r_k
        m = self.count[env] - slot  # steps summed: n, or those up to the episode's end
        out = (self.obs[env, slot], self.act[env, slot], ret[env, slot], next_obs[env],
               np.asarray(terminated, dtype=np.float32)[env], self.gamma ** m)
        slide = full & ~ended  # the window moves on by one step
        self.obs[slide, :-1], self.act[slide, :-1], self.rew[slide, :-1] = \
            self.obs[slide, 1:], self.act[slide, 1:], self.rew[slide, 1:]
        self.count[slide] -= 1
        self.count[ended] = 0
        return env, out


class FailureTrace:
    """The last ``window`` transitions of every env's episode, handed over when it ends in a collision.

    Collisions are rare in the replay (about 0.2 % of an RLPD run's agent transitions),
    and the critics under-fit them: on the transitions that end in one (target -10) a
    95-minute run's Q is -3.6, on those that end in arrival (+10) 8.7. The transitions
    of the ``window`` steps before each collision go to a failure replay as well, from
    which a fixed share of every batch is drawn (``fail_share``); each keeps its own
    n-step target, so only how often the critics see them changes.
    """

    def __init__(self, envs: int, window: int):
        if window < 1:
            raise ValueError(f"a failure trace needs a window >= 1, got {window}")
        self.window = window
        self.rows: list[deque] = [deque(maxlen=window) for _ in range(envs)]

    def add(self, env: np.ndarray, rows: tuple[np.ndarray, ...]) -> None:
        """The transitions an n-step step emitted (:meth:`NStep.step_by_env`), by env."""
        for j, i in enumerate(env):
            self.rows[i].append(tuple(r[j] for r in rows))

    def end(self, ended: np.ndarray, collided: np.ndarray) -> tuple[np.ndarray, ...] | None:
        """Episodes ``ended`` (N,) finished, ``collided`` (N,) of them in a collision: the
        collided ones' traces as transitions (or None), every ended trace cleared."""
        out = [row for i in np.flatnonzero(ended & collided) for row in self.rows[i]]
        for i in np.flatnonzero(ended):
            self.rows[i].clear()
        return tuple(np.stack(col) for col in zip(*out)) if out else None


class ReplayBuffer:
    """Ring buffer in preallocated tensors (no Python lists) of (s, a, R, s', done, discount).

    ``gamma`` is a one-step transition's discount: what :meth:`add` stores when given none,
    and what a checkpoint from before the discount column is filled with.
    """

    def __init__(self, obs_dim: int, act_dim: int, capacity: int, gamma: float = SACConfig.gamma):
        self.capacity, self.gamma = capacity, gamma
        self.obs = torch.zeros((capacity, obs_dim))
        self.next_obs = torch.zeros((capacity, obs_dim))
        self.act = torch.zeros((capacity, act_dim))
        self.rew = torch.zeros(capacity)
        self.done = torch.zeros(capacity)
        self.discount = torch.zeros(capacity)
        self.pos = 0
        self.full = False

    def __len__(self) -> int:
        return self.capacity if self.full else self.pos

    def add(self, obs, act, rew, next_obs, done, discount=None) -> None:
        """Add a batch of transitions (N, .) (numpy or torch); ``discount`` None: gamma each."""
        n = len(rew)
        idx = (torch.arange(n) + self.pos) % self.capacity
        self.obs[idx] = torch.as_tensor(obs, dtype=torch.float32)
        self.act[idx] = torch.as_tensor(act, dtype=torch.float32)
        self.rew[idx] = torch.as_tensor(rew, dtype=torch.float32)
        self.next_obs[idx] = torch.as_tensor(next_obs, dtype=torch.float32)
        self.done[idx] = torch.as_tensor(done, dtype=torch.float32)
        self.discount[idx] = self.gamma if discount is None else torch.as_tensor(discount, dtype=torch.float32)
        self.full = self.full or self.pos + n >= self.capacity
        self.pos = (self.pos + n) % self.capacity

    def sample(self, batch: int, generator: torch.Generator | None = None):
        """(obs, act, R, next_obs, done, discount) of ``batch`` transitions drawn uniformly."""
        idx = torch.randint(0, len(self), (batch,), generator=generator)
        return self.obs[idx], self.act[idx], self.rew[idx], self.next_obs[idx], self.done[idx], self.discount[idx]

    def state_dict(self) -> dict:
        n = len(self)
        return {"obs": self.obs[:n].clone(), "act": self.act[:n].clone(), "rew": self.rew[:n].clone(),
                "next_obs": self.next_obs[:n].clone(), "done": self.done[:n].clone(),
                "discount": self.discount[:n].clone(), "pos": self.pos, "full": self.full}

    def load_state_dict(self, d: dict) -> None:
        """Restore :meth:`state_dict`'s buffer; one without a discount column held one-step transitions (gamma)."""
        n = len(d["rew"])
        for k in ("obs", "act", "rew", "next_obs", "done"):
            getattr(self, k)[:n] = d[k]
        self.discount[:n] = d["discount"] if "discount" in d else self.gamma
        self.pos, self.full = int(d["pos"]), bool(d["full"])


def critic_loss(q1: nn.Module, q2: nn.Module, q1_t: nn.Module, q2_t: nn.Module, actor: Actor, alpha: torch.Tensor,
                obs, act, rew, next_obs, done, discount) -> tuple[torch.Tensor, torch.Tensor]:
    """(L_Q, mean Q estimate) for a batch as :meth:`ReplayBuffer.sample` draws it: the soft
    Bellman target with the twin minimum and each transition's own discount (gamma^m),

        y = R + discount (1 - done) [ min_j Q'_j(s', a') - alpha log pi(a'|s') ],  a' ~ pi(.|s').
    """
    with torch.no_grad():
        a2, logp2 = actor.sample(next_obs)
        q_next = torch.min(q1_t(next_obs, a2), q2_t(next_obs, a2)) - alpha * logp2
        y = rew + discount * (1.0 - done) * q_next
    p1, p2 = q1(obs, act), q2(obs, act)
    return F.mse_loss(p1, y) + F.mse_loss(p2, y), p1.detach().mean()


def actor_loss(q1: nn.Module, q2: nn.Module, actor: Actor, alpha: torch.Tensor, obs) -> tuple[torch.Tensor, torch.Tensor]:
    """(L_pi, log pi of the sampled actions)."""
    a, logp = actor.sample(obs)
    q = torch.min(q1(obs, a), q2(obs, a))
    return (alpha * logp - q).mean(), logp


def prior_loss(actor: Actor, prior: Actor, obs) -> torch.Tensor:
    """mean |tanh m(s) - tanh m_prior(s)|^2 (summed over action dims).

    With a mode head, + CE(l(s), argmax l_prior(s)): SAC's gradient reaches only the
    committed mode's mean, never the argmax, so this term is what keeps the mode choice
    the prior's while the shared layers move.
    """
    with torch.no_grad():
        target = torch.tanh(prior(obs)[0])
        k = prior.heads(obs)[1].argmax(-1) if prior.modes else None
    loss = ((torch.tanh(actor(obs)[0]) - target) ** 2).sum(-1).mean()
    if k is not None:
        loss = loss + torch.nn.functional.cross_entropy(actor.heads(obs)[1], k)
    return loss


def mode_onehot(k: torch.Tensor) -> torch.Tensor:
    """(..., MODES) one-hot of mode indices k (...)."""
    return F.one_hot(k, MODES).to(torch.float32)


def _mode_q(q1: nn.Module, q2: nn.Module, obs: torch.Tensor, acts: torch.Tensor) -> torch.Tensor:
    """min_j Q_j(s, a_k, k) for every mode: obs (B, D), acts (B, MODES, 3) -> (B, MODES)."""
    b = obs.shape[0]
    x = obs.unsqueeze(1).expand(b, MODES, obs.shape[-1]).reshape(b * MODES, -1)
    onehot = torch.eye(MODES).expand(b, MODES, MODES).reshape(b * MODES, MODES)
    a = torch.cat([acts.reshape(b * MODES, -1), onehot], dim=-1)
    return torch.min(q1(x, a), q2(x, a)).reshape(b, MODES)


def mode_critic_loss(q1: nn.Module, q2: nn.Module, q1_t: nn.Module, q2_t: nn.Module, actor: Actor,
                     alpha: torch.Tensor, beta: torch.Tensor, obs, act, rew, next_obs, done,
                     discount) -> tuple[torch.Tensor, torch.Tensor]:
    """(L_Q, mean Q) with mode actions (module docstring): ``act`` holds (a, onehot k)."""
    with torch.no_grad():
        a2, logp2, logk2 = actor.sample_modes(next_obs)
        v = (logk2.exp() * (_mode_q(q1_t, q2_t, next_obs, a2) - alpha * logp2 - beta * logk2)).sum(-1)
        y = rew + discount * (1.0 - done) * v
    p1, p2 = q1(obs, act), q2(obs, act)
    return F.mse_loss(p1, y) + F.mse_loss(p2, y), p1.detach().mean()


def mode_actor_loss(q1: nn.Module, q2: nn.Module, actor: Actor, alpha: torch.Tensor, beta: torch.Tensor,
                    obs) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(L_pi, sum_k p_k log pi(a_k|s,k), sum_k p_k log p_k, sum_k p_k dim_k), each (B,) but L_pi."""
    a, logp, logk = actor.sample_modes(obs)
    p = logk.exp()
    q = _mode_q(q1, q2, obs, a)
    loss = (p * (beta * logk + alpha * logp - q)).sum(-1).mean()
    dims = torch.as_tensor(MODE_DIMS, dtype=p.dtype)
    return loss, (p * logp).sum(-1), (p * logk).sum(-1), (p.detach() * dims).sum(-1)


def alpha_loss(log_alpha: torch.Tensor, logp: torch.Tensor, target_entropy: float) -> torch.Tensor:
    return (-log_alpha * (logp.detach() + target_entropy)).mean()


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """theta' <- tau theta + (1 - tau) theta'."""
    for t, s in zip(target.parameters(), source.parameters()):
        t.mul_(1.0 - tau).add_(s, alpha=tau)


class SAC:
    """Actor, twin critics with targets, temperature, and their optimisers."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: SACConfig = SACConfig(),
                 cones: tuple[float, float] | None = None):
        """``cones``: the robot's (k_SM, k_OM) (:func:`services.policy.networks.mode_cones`), needed
        with ``cfg.mode_actions``."""
        self.cfg = cfg
        if cfg.mode_actions and (cones is None or cfg.modes != MODES):
            raise ValueError(f"mode actions need modes={MODES} and the robot's mode cones")
        self.actor = Actor(obs_dim, act_dim, cfg.hidden, cfg.modes, cones if cfg.mode_actions else None)
        width = cfg.hidden if cfg.critic_hidden is None else cfg.critic_hidden
        critic_act = act_dim + (MODES if cfg.mode_actions else 0)  # (a, onehot k) with mode actions
        self.q1, self.q2 = (Critic(obs_dim, critic_act, width, cfg.critic_layers, cfg.critic_layernorm,
                                   cfg.critic_dropout) for _ in range(2))
        self.q1_t, self.q2_t = copy.deepcopy(self.q1), copy.deepcopy(self.q2)
        for m in (*self.q1_t.modules(), *self.q2_t.modules()):
            if isinstance(m, SparseDropout):  # the targets' dropout masks: not the copies of the critics'
                m.reseed()
        for p in (*self.q1_t.parameters(), *self.q2_t.parameters()):
            p.requires_grad_(False)
        self.log_alpha = torch.tensor(float(torch.log(torch.tensor(cfg.init_alpha))), requires_grad=True)
        self.target_entropy = -float(act_dim)
        self.opt_actor = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr_actor)
        self.opt_critic = torch.optim.Adam([*self.q1.parameters(), *self.q2.parameters()], lr=cfg.lr_critic)
        self.opt_alpha = torch.optim.Adam([self.log_alpha], lr=cfg.lr_alpha)
        self.log_beta = torch.tensor(float(torch.log(torch.tensor(cfg.init_alpha))), requires_grad=True)  # the mode's
        self.opt_beta = torch.optim.Adam([self.log_beta], lr=cfg.lr_alpha)
        self.updates = 0
        self.prior: Actor | None = None  # frozen actor the regulariser pulls towards (None: plain SAC)
        self.prior_weight = 0.0

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.exp().detach()

    @property
    def beta(self) -> torch.Tensor:
        """The mode choice's temperature (mode actions)."""
        return self.log_beta.exp().detach()

    def critic_loss(self, batch) -> tuple[torch.Tensor, torch.Tensor]:
        """(L_Q, mean Q) on ``batch``, for this agent's action kind."""
        if self.cfg.mode_actions:
            return mode_critic_loss(self.q1, self.q2, self.q1_t, self.q2_t, self.actor, self.alpha, self.beta, *batch)
        return critic_loss(self.q1, self.q2, self.q1_t, self.q2_t, self.actor, self.alpha, *batch)

    @torch.no_grad()
    def explore(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Sampled actions to drive the envs with: (B, 3) twists, or with mode actions (B, 3 + 4)
        rows (a_k, onehot k), k ~ pi(.|s) (the replay buffer's action)."""
        if not self.cfg.mode_actions:
            return self.actor.sample(obs)[0]
        a, _, logk = self.actor.sample_modes(obs)
        k = torch.multinomial(logk.exp(), 1, generator=generator)[:, 0]
        return torch.cat([a[torch.arange(len(k)), k], mode_onehot(k)], dim=-1)

    def update(self, batch) -> dict[str, float]:
        """One critic, actor and temperature step and the target update on ``batch``
        (:meth:`ReplayBuffer.sample`'s six tensors); the step's losses and estimates."""
        if self.cfg.mode_actions:
            return self._mode_update(batch)
        obs, act, rew, next_obs, done, discount = batch
        lq, q_mean = critic_loss(self.q1, self.q2, self.q1_t, self.q2_t, self.actor, self.alpha,
                                 obs, act, rew, next_obs, done, discount)
        self.opt_critic.zero_grad(set_to_none=True)
        lq.backward()
        self.opt_critic.step()
        lpi, logp = actor_loss(self.q1, self.q2, self.actor, self.alpha, obs)
        if self.prior is not None and self.prior_weight > 0:
            lpi = lpi + self.prior_weight * q_mean.abs() * prior_loss(self.actor, self.prior, obs)
        self.opt_actor.zero_grad(set_to_none=True)
        lpi.backward()
        self.opt_actor.step()
        la = torch.tensor(0.0)
        if self.cfg.autotune:
            la = alpha_loss(self.log_alpha, logp, self.target_entropy)
            self.opt_alpha.zero_grad(set_to_none=True)
            la.backward()
            self.opt_alpha.step()
        soft_update(self.q1_t, self.q1, self.cfg.tau)
        soft_update(self.q2_t, self.q2, self.cfg.tau)
        self.updates += 1
        return {"loss_q": lq.item(), "loss_pi": lpi.item(), "loss_alpha": la.item(), "q": q_mean.item(),
                "alpha": self.alpha.item(), "entropy": -logp.detach().mean().item()}

    def _mode_update(self, batch) -> dict[str, float]:
        """:meth:`update` with mode actions (module docstring)."""
        lq, q_mean = self.critic_loss(batch)
        self.opt_critic.zero_grad(set_to_none=True)
        lq.backward()
        self.opt_critic.step()
        lpi, logp, neg_h, dims = mode_actor_loss(self.q1, self.q2, self.actor, self.alpha, self.beta, batch[0])
        self.opt_actor.zero_grad(set_to_none=True)
        lpi.backward()
        self.opt_actor.step()
        la = lb = torch.tensor(0.0)
        if self.cfg.autotune:
            la = (-self.log_alpha * (logp.detach() - dims)).mean()  # H_target = -dim of the chosen mode
            lb = (-self.log_beta * (neg_h.detach() + self.cfg.mode_entropy)).mean()
            self.opt_alpha.zero_grad(set_to_none=True)
            self.opt_beta.zero_grad(set_to_none=True)
            (la + lb).backward()
            self.opt_alpha.step()
            self.opt_beta.step()
        soft_update(self.q1_t, self.q1, self.cfg.tau)
        soft_update(self.q2_t, self.q2, self.cfg.tau)
        self.updates += 1
        return {"loss_q": lq.item(), "loss_pi": lpi.item(), "loss_alpha": la.item(), "q": q_mean.item(),
                "alpha": self.alpha.item(), "entropy": -logp.detach().mean().item(),
                "beta": self.beta.item(), "mode_entropy": -neg_h.detach().mean().item()}

    def state_dict(self) -> dict:
        return {"actor": self.actor.state_dict(), "q1": self.q1.state_dict(), "q2": self.q2.state_dict(),
                "q1_t": self.q1_t.state_dict(), "q2_t": self.q2_t.state_dict(), "log_alpha": self.log_alpha.detach(),
                "opt_actor": self.opt_actor.state_dict(), "opt_critic": self.opt_critic.state_dict(),
                "opt_alpha": self.opt_alpha.state_dict(), "updates": self.updates,
                "log_beta": self.log_beta.detach(), "opt_beta": self.opt_beta.state_dict()}

    def load_state_dict(self, d: dict) -> None:
        for k in ("actor", "q1", "q2", "q1_t", "q2_t"):
            getattr(self, k).load_state_dict(d[k])
        with torch.no_grad():
            self.log_alpha.copy_(d["log_alpha"])
        self.opt_actor.load_state_dict(d["opt_actor"])
        self.opt_critic.load_state_dict(d["opt_critic"])
        self.opt_alpha.load_state_dict(d["opt_alpha"])
        self.updates = int(d["updates"])
        if "log_beta" in d:  # (a checkpoint from before mode actions has none)
            with torch.no_grad():
                self.log_beta.copy_(d["log_beta"])
            self.opt_beta.load_state_dict(d["opt_beta"])
