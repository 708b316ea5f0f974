"""Multi-intent GRPO: group-relative advantages, the clipped path-ratio objective and the k3 reference penalty.

DIAL §3.2 eq. (3), advantages normalised within the K proposals of a scene:

    A_i = (R_i − mean_j R_j) / (std_j R_j + ε)

(population std; a group whose rewards are all equal gets A = 0, and the fraction of such groups is reported).
Such a group carries no signal, so it is left out of the update altogether, as DAPO's dynamic sampling filters
it (not in DIAL): its samples add nothing to the k3 term either, and a batch of only such groups moves no
parameter (the recipe then skips the optimizer step, so Adam's momentum does not move them either).

DIAL §3.4 eqs. (5)–(6), with the stored SDE path log-prob log p_old(τ_i | x, c_i) and its replay under θ:

    ρ_i = exp(log p_θ(τ_i) − log p_old(τ_i))
    L_GRPO = −(1/K) Σ_i min(ρ_i A_i, clip(ρ_i, 1 − ε_low, 1 + ε_high) A_i)         ε_low = ε_high = 0.2
    R_ref = exp(Δ_i) − Δ_i − 1,   Δ_i = log p_θ0(τ_i) − log p_θ(τ_i)                 (k3, on the path log-prob)
    loss = L_GRPO + β · mean R_ref                                                    β = 0.002

θ0 is the frozen SFT policy: a copy of the actor's parameters held as buffers (no optimizer state), swapped in to
replay the reference log-prob with the same computation as the replay under θ — autograd on, its output detached —
so that at θ = θ0 the two agree bit for bit (replayed without autograd, kernels differ by ~1e-5 and the k3 term
becomes noise that Adam scales to full steps). A parameter that does not train (``requires_grad=False`` when the
loss is built, e.g. a VLA's frozen vision-language model) is its own reference: the reference holds the actor's
tensor rather than a copy (``share_frozen``; at SmolVLA's released size 1.8 GB less, docs/vla.md).

Works with any actor exposing ``get_dist(td)`` whose ``log_prob(action)`` is the sample's log-prob (a trailing
event dimension is summed), e.g. :class:`~dial_trl.policy.actor.IntentFlowActor` or a TorchRL Gaussian actor.

Where the groups are (the traps of composing with plain TorchRL, each an error rather than a silent zero):

* a batch ``[G, K]`` has its groups along ``group_dim`` (default −1); a trailing batch dim of size 1 (the time
  dim a TorchRL ``Collector`` adds to a one-step env: ``[G, K, 1]``) is squeezed first, so it is never taken for
  groups of one;
* a flat batch ``[M]`` (a replay-buffer minibatch) must carry an ``advantage`` entry — computed before the data
  entered the buffer, e.g. by :class:`GroupAdvantage` as the buffer's transform — or ``group_id`` s to regroup
  by; otherwise advantages would be normalised across unrelated scenes, and the loss refuses it.

Why not the maintained pieces. torchrl's ``ClipPPOLoss`` computes the clipped term of eq. (5) from the same
``sample_log_prob`` and ``advantage`` entries, and works with :class:`GroupAdvantage` (tested), but it has no
penalty against a *frozen* reference on the replayed path log-prob (its KL options are to the previous policy or
an entropy bonus, and a flow path has no closed-form entropy), no zero-spread filtering, and it would replay the
path once more for the reference. torchrl's ``MCAdvantage`` (LLM GRPO) groups by a string prompt, normalises with
the sample std (eq. (3) uses the population std over the K proposals) and keeps incomplete groups in memory
queues that a checkpoint does not hold, so an interrupted run would lose or mix them; :class:`GroupAdvantage`
takes whole groups only.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictParams
from torchrl.envs.transforms import Transform
from torchrl.objectives import LossModule

from dial_trl import keys

CLIP_EPSILON = 0.2  # DIAL §3.4 / §4.1
KL_COEF = 0.002  # DIAL §3.4 / §4.1 (β)
#: |Δ| of the k3 term is clamped to this before exp(Δ), so a drifting path log-prob cannot overflow (not in DIAL).
KL_DELTA_CLAMP = 20.0
ADVANTAGE_EPS = 1e-6
#: What :class:`MultiIntentGRPOLoss` writes (TorchRL's ``GRPOLoss`` names where they mean the same).
OUT_KEYS = (
    "loss_objective",
    "loss_kl_to_ref",
    "clip_fraction",
    "ratio_mean",
    "ratio_std",
    "ESS",
    "kl_to_ref",
    "kl_approx",
    "zero_spread_fraction",
    "advantage_abs_mean",
)
#: Output keys renamed to TorchRL's ``GRPOLoss`` names: former name -> name. ``select_out_keys`` still reads the
#: former ones (deprecated); the output holds the new ones only (a ``loss_*`` key twice would count twice in a sum).
RENAMED_OUT_KEYS = {"loss_kl_ref": "loss_kl_to_ref", "kl_ref": "kl_to_ref", "ess": "ESS", "approx_kl_old": "kl_approx"}


def group_relative_advantages(reward: torch.Tensor, eps: float = ADVANTAGE_EPS) -> tuple[torch.Tensor, torch.Tensor]:
    """DIAL eq. (3) along the last dim of ``reward`` [..., K]: returns (advantages [..., K], zero_spread [...]).

    A group whose rewards are equal (to float rounding) has zero spread and gets exactly zero advantage.
    """
    mean = reward.mean(dim=-1, keepdim=True)
    std = reward.std(dim=-1, keepdim=True, unbiased=False)
    zero = std <= 1e-6 * torch.clamp(mean.abs(), min=1.0)
    adv = torch.where(zero, torch.zeros_like(reward), (reward - mean) / (std + eps))
    return adv, zero.squeeze(-1)


def group_advantages(reward: torch.Tensor, eps: float = ADVANTAGE_EPS) -> tuple[torch.Tensor, torch.Tensor]:
    """Deprecated name of :func:`group_relative_advantages` (beside :func:`grouped_advantages`, of a batch)."""
    warnings.warn("group_advantages is now group_relative_advantages", DeprecationWarning, stacklevel=2)
    return group_relative_advantages(reward, eps)


def grouped_by_id(x: torch.Tensor, group_id: torch.Tensor, group_size: int | None = None) -> torch.Tensor:
    """Regroup a flat [M] tensor into [G, K] by ``group_id`` (equal-size groups), for flat replay batches;
    ``group_size`` given, every group must hold exactly that many samples (whole groups)."""
    order = torch.argsort(group_id, stable=True)
    ids, counts = torch.unique_consecutive(group_id[order], return_counts=True)
    if group_size is not None and not torch.all(counts == group_size):
        partial = ids[counts != group_size].tolist()[:5]
        raise ValueError(
            f"a flat batch regrouped by id must hold whole groups of {group_size} samples; groups {partial} hold "
            f"{counts[counts != group_size].tolist()[:5]}: a part of a group would be normalised on its own. Sample "
            "whole groups, or compute advantages before the replay buffer (GroupAdvantage as its transform)"
        )
    if not torch.all(counts == counts[0]):
        raise ValueError("groups must all have the same size")
    return x[order].reshape(ids.numel(), int(counts[0]))


def _dim_names(td: TensorDictBase) -> list[str | None]:
    try:
        names = td.names
    except (RuntimeError, ValueError, NotImplementedError):  # lazy stacks and some views have none
        return [None] * td.batch_dims
    return list(names) if names is not None else [None] * td.batch_dims


def squeeze_time(td: TensorDictBase) -> TensorDictBase:
    """The batch as GRPO groups ``[G, K]`` (or flat ``[M]``): a collector's time dim for one-step episodes dropped
    (``[G, K, 1] → [G, K]``), anything that is not one-step samples refused.

    Refused, each a :class:`ValueError` rather than advantages normalised over the wrong samples:

    * a dim that TorchRL's collectors name ``"time"`` holding more than one step — ``[N, T]`` from a batch-``[N]``
      env collected over T steps would otherwise be read as N groups of T samples, and ``[G, K, T]`` as groups
      normalised over time;
    * a batch with more than two dims left once trailing size-1 dims are gone;
    * a ``("next", "done")`` entry that is False anywhere: GRPO scores whole one-step trajectories (DIAL §3.2; the
      scene bandit ends every episode after its one step), so a sample whose episode goes on is no proposal.
    """
    for dim, name in enumerate(_dim_names(td)):
        if name == "time" and td.batch_size[dim] > 1:
            raise ValueError(
                f"batch {tuple(td.batch_size)}: dim {dim} is a collector's time dim of {td.batch_size[dim]} time "
                "steps, not K samples of a scene; GRPO groups are [G, K] one-step samples. Collect one step per "
                "scene (frames_per_batch = the env's batch numel) from a [G, K] env such as SceneBanditEnv"
            )
    while td.batch_dims > 1 and td.batch_size[-1] == 1:
        td = td.squeeze(-1)
    if td.batch_dims > 2:
        raise ValueError(
            f"batch {tuple(td.batch_size)}: GRPO groups are [G, K] (or [G, K, 1]), but the last dim holds "
            f"{td.batch_size[-1]} time steps; collect one step per scene (frames_per_batch = the env's batch "
            "numel) or reshape to [G, K] yourself"
        )
    done = td.get(("next", keys.DONE), None)
    if done is not None and not bool(done.all()):
        raise ValueError(
            f"('next', 'done') is False for {int((~done.bool()).sum())} of {done.numel()} samples: GRPO takes "
            "one-step samples (a whole trajectory per step, as SceneBanditEnv emits), and these episodes go on"
        )
    return td


def grouped_advantages(
    td: TensorDictBase,
    reward_key: NestedKey = ("next", keys.REWARD),
    group_dim: int = -1,
    group_key: NestedKey = keys.GROUP_ID,
    eps: float = ADVANTAGE_EPS,
    *,
    group_size: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """DIAL eq. (3) for a batch: ``(advantages [td.batch_size], zero_spread [groups])``.

    ``td`` is ``[G, K]`` (groups along ``group_dim``; trailing size-1 dims squeezed by the caller) or flat ``[M]``
    with ``group_key`` ids (each group exactly ``group_size`` samples when given). A flat batch without ids cannot
    be grouped, and a ``[G, K]`` batch whose ids vary within a group has its groups along another dim: both
    :class:`ValueError`.
    """
    reward = td.get(reward_key)
    reward = reward.reshape(td.batch_size) if reward.numel() == td.batch_size.numel() else reward
    if not torch.isfinite(reward).all():
        bad = (~torch.isfinite(reward)).nonzero().tolist()[:5]
        raise ValueError(
            f"non-finite rewards at batch index {bad} (group = all but the last index of a [G, K] batch): the "
            "group's advantages would all be NaN; fix the reward function or drop those samples"
        )
    if td.batch_dims == 1:
        ids = td.get(group_key, None)
        if ids is None:
            raise ValueError(
                f"a flat batch {tuple(td.batch_size)} without an advantage entry cannot be grouped: pass [G, K] "
                f"groups, or carry {group_key!r} ids, or compute advantages before the replay buffer "
                "(dial_trl.objectives.GroupAdvantage as its transform)"
            )
        ids = ids.reshape(-1)
        order = torch.argsort(ids, stable=True)
        adv, zero = group_relative_advantages(grouped_by_id(reward, ids, group_size), eps)
        out = torch.empty_like(reward)
        out[order] = adv.reshape(-1)
        return out, zero
    ids = td.get(group_key, None)
    if ids is not None:
        along = ids.reshape(td.batch_size).movedim(group_dim, -1)
        if not torch.all(along == along[..., :1]):
            raise ValueError(
                f"the {group_key!r} ids of a batch {tuple(td.batch_size)} vary along group_dim={group_dim}: its "
                "groups lie along another dim (a [K, G] layout?); pass group_dim for where the K samples are, or "
                "transpose the batch to [G, K]"
            )
    adv, zero = group_relative_advantages(reward.movedim(group_dim, -1), eps)
    return adv.movedim(-1, group_dim), zero


def sample_zero_spread(
    td: TensorDictBase, zero: torch.Tensor, group_dim: int = -1, group_key: NestedKey = keys.GROUP_ID
) -> torch.Tensor:
    """Per sample [td.batch_size]: whether its group has zero spread, from :func:`grouped_advantages`' per-group
    ``zero``."""
    if td.batch_dims == 1:
        ids = td.get(group_key).reshape(-1)
        return zero[torch.unique(ids, sorted=True, return_inverse=True)[1]].reshape(td.batch_size)
    return zero.unsqueeze(group_dim).expand(td.batch_size)


class GroupAdvantage(Transform):
    """Computes group-relative advantages (DIAL eq. (3)) when data is *written* to a replay buffer, like
    torchrl's ``MCAdvantage`` for LLM GRPO, so that flat minibatches sampled later carry them.

    Use as ``ReplayBuffer(storage=..., transform=GroupAdvantage())`` and ``rb.extend(batch)`` with grouped batches
    (``[G, K]``, ``[G, K, 1]`` from a ``Collector``, or flat with ``group_id``); they are stored flat, one entry
    per sample, with their ``advantage`` shaped ``[..., 1]`` as TorchRL's advantage estimators write it (the one
    shape :mod:`dial_trl.keys` documents; ``ClipPPOLoss`` reads it per sample). Reading from the buffer passes data
    through unchanged.

    Every ``extend`` must hold whole groups, since a group's advantages are computed from the samples written
    together: ``group_size`` (K) is the size every group must have; None takes it from the first grouped batch
    written, and a flat batch regrouped by ``group_id`` needs it known (given, or learned from an earlier grouped
    batch). A group split over two ``extend`` calls, or a single sample written alone, is a :class:`ValueError`.

    ``keep_groups=True`` stores each scene group as one element (``[G, K]`` batches stay ``[G, K]``), for a storage
    of whole groups whose minibatches keep the actor's shared prefix (:mod:`dial_trl.objectives.grpo_update`).
    """

    def __init__(
        self,
        *,
        reward_key: NestedKey = ("next", keys.REWARD),
        advantage_key: NestedKey = keys.ADVANTAGE,
        group_dim: int = -1,
        group_key: NestedKey = keys.GROUP_ID,
        eps: float = ADVANTAGE_EPS,
        group_size: int | None = None,
        keep_groups: bool = False,
    ):
        super().__init__(in_keys=[reward_key], out_keys=[advantage_key])
        self.keep_groups = keep_groups
        if group_size is not None and group_size < 2:
            raise ValueError(f"group_size must be at least 2 samples, got {group_size}")
        self.reward_key, self.advantage_key = reward_key, advantage_key
        self.group_dim, self.group_key, self.eps = group_dim, group_key, eps
        self.group_size = group_size

    def _check_size(self, td: TensorDictBase) -> int | None:
        """The group size this batch must be checked against (flat batches), after checking a grouped one."""
        if td.batch_dims == 1:
            if self.group_size is None:
                raise ValueError(
                    f"a flat batch {tuple(td.batch_size)} written to the buffer: GroupAdvantage normalises the "
                    "samples written together, so it needs group_size=K to refuse a part of a group (or write "
                    "[G, K] batches, which hold whole groups)"
                )
            return self.group_size
        k = td.batch_size[self.group_dim]
        if self.group_size is None:
            if k < 2:
                raise ValueError(f"batch {tuple(td.batch_size)}: groups of {k} sample have no spread to normalise")
            self.group_size = int(k)
        elif k != self.group_size:
            raise ValueError(
                f"batch {tuple(td.batch_size)}: groups of {k} samples, but this buffer's groups hold "
                f"{self.group_size} (a group split over extend calls is normalised in parts)"
            )
        return None

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        td = squeeze_time(tensordict)
        size = self._check_size(td)
        adv, zero = grouped_advantages(td, self.reward_key, self.group_dim, self.group_key, self.eps, group_size=size)
        td.set(self.advantage_key, adv.detach().unsqueeze(-1))
        td.set(keys.ZERO_SPREAD, sample_zero_spread(td, zero, self.group_dim, self.group_key))
        if self.keep_groups:
            if td.batch_dims != 2:
                raise ValueError(f"keep_groups stores [G, K] batches as G groups; got {tuple(td.batch_size)}")
            return td
        return td.reshape(-1)  # stored as samples: minibatches then mix groups freely

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict  # sampling: advantages were computed at write time

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict)


def _reference_copy(share_frozen: bool) -> Callable[[torch.Tensor], torch.Tensor]:
    """The reference's tensor of one actor tensor: a copy, or — a frozen parameter, with ``share_frozen`` — the
    parameter's own storage (buffers are always copied: a BatchNorm's statistics move without gradients)."""

    def copy(t: torch.Tensor) -> torch.Tensor:
        frozen = isinstance(t, torch.nn.Parameter) and not t.requires_grad
        return t.data if share_frozen and frozen else t.data.clone()

    return copy


def _reference_view(ref: torch.Tensor, current: torch.Tensor) -> torch.Tensor:
    """A view of a reference tensor asking for gradients where the actor's own does; a shared reference whose
    parameter trains again is refused (it would move with the actor)."""
    if current.requires_grad and ref.data_ptr() == current.data_ptr() and ref.numel():
        raise RuntimeError(
            "a parameter frozen when MultiIntentGRPOLoss was built trains now, and the loss shares its reference "
            "with it (share_frozen=True): build the loss after unfreezing, or with share_frozen=False"
        )
    return ref.detach().requires_grad_(current.requires_grad)


def _reference_loaded(module: MultiIntentGRPOLoss, incompatible: object) -> None:
    """After ``load_state_dict`` the reference is a saved one (a resume): the actor may legitimately differ."""
    module._reference_checked = True


class MultiIntentGRPOLoss(LossModule):
    """Clipped GRPO on path log-probs with a k3 reference penalty (see module doc).

    Args:
        actor_network: the trained actor; must expose ``get_dist(td)``.
        clip_epsilon: ε for both sides, or ``(ε_low, ε_high)``.
        kl_to_ref_coeff: β of the reference penalty (0 disables the reference replay); TorchRL's ``GRPOLoss`` name
            (``kl_coef``, the former name, is a deprecated alias).
        advantage_eps: ε in the advantage denominator.
        kl_delta_clamp: |Δ| is clamped to this before exp(Δ) so a drifting path log-prob cannot overflow.
        group_dim: the batch dim that holds the K samples of a group (default −1).
        group_size: K, needed only to regroup a flat batch by ``group_id`` here (a minibatch must then hold whole
            groups); flat batches with advantages from :class:`GroupAdvantage` need none.
        share_frozen: the reference of a parameter frozen when the loss is built is that parameter itself, not a
            copy (it never moves while frozen). A parameter unfrozen later would move its reference with it: the
            loss then raises; build the loss after unfreezing, or with ``share_frozen=False``.

    Input: a TensorDict ``[G, K]`` (or ``[G, K, 1]``, or flat ``[M]`` with an ``advantage`` entry or
    ``group_id`` s; see module doc) with the stored log-prob, the action, and either an ``advantage`` entry or the
    reward under ``("next", "reward")``. Keys are remappable with :meth:`set_keys`; the stored log-prob key
    defaults to the actor's ``log_prob_key`` when it has one. :attr:`in_keys` lists what is read.
    :meth:`refresh_reference` makes the current weights the new frozen reference. The reference is the actor's
    weights when the loss is built: the first call warns if the actor's weights differ from it by then (weights
    loaded after the loss was built) unless the reference itself was loaded from a state dict (a resume).

    Output keys: ``loss_objective``, ``loss_kl_to_ref`` and detached diagnostics ``clip_fraction``,
    ``ratio_mean``, ``ratio_std``, ``ESS`` (effective sample size of ρ as a fraction of the batch), ``kl_to_ref``
    (mean k3), ``kl_approx`` (mean log p_old − log p_θ), ``zero_spread_fraction``, ``advantage_abs_mean``.
    """

    @dataclass
    class _AcceptedKeys:
        action: str = keys.ACTION
        sample_log_prob: str = keys.ACTION_LOG_PROB
        reward: tuple = ("next", keys.REWARD)
        advantage: str = keys.ADVANTAGE
        group_id: str = keys.GROUP_ID
        zero_spread: str = keys.ZERO_SPREAD

    default_keys = _AcceptedKeys
    out_keys = list(OUT_KEYS)

    def __init__(
        self,
        actor_network: TensorDictModuleBase,
        *,
        clip_epsilon: float | tuple[float, float] = CLIP_EPSILON,
        kl_to_ref_coeff: float = KL_COEF,
        advantage_eps: float = ADVANTAGE_EPS,
        kl_delta_clamp: float = KL_DELTA_CLAMP,
        group_dim: int = -1,
        group_size: int | None = None,
        share_frozen: bool = True,
        kl_coef: float | None = None,
    ):
        super().__init__()
        if kl_coef is not None:
            warnings.warn(
                "MultiIntentGRPOLoss(kl_coef=...) is deprecated: use kl_to_ref_coeff (TorchRL's GRPOLoss name)",
                DeprecationWarning,
                stacklevel=2,
            )
            kl_to_ref_coeff = kl_coef
        if not hasattr(actor_network, "get_dist"):
            raise TypeError("the actor must expose get_dist(td) (TorchRL convention)")
        if not (kl_to_ref_coeff >= 0 and kl_to_ref_coeff < float("inf")):
            raise ValueError(f"kl_to_ref_coeff must be a finite number >= 0, got {kl_to_ref_coeff}")
        if group_size is not None and group_size < 2:
            raise ValueError(f"group_size must be at least 2 samples, got {group_size}")
        self.actor_network = actor_network
        self.group_dim, self.group_size = group_dim, group_size
        log_prob_key = getattr(actor_network, "log_prob_key", None)
        if not (isinstance(log_prob_key, str | tuple) and log_prob_key):  # TorchRL's ProbabilisticActor
            names = getattr(actor_network, "log_prob_keys", None)
            log_prob_key = names[0] if isinstance(names, list | tuple) and len(names) == 1 else None
        if isinstance(log_prob_key, str | tuple) and log_prob_key:
            self.set_keys(sample_log_prob=log_prob_key)
        action_key = getattr(actor_network, "action_key", None)
        if isinstance(action_key, str | tuple) and action_key:
            self.set_keys(action=action_key)
        eps = (clip_epsilon, clip_epsilon) if isinstance(clip_epsilon, float | int) else tuple(clip_epsilon)
        if len(eps) != 2 or not all(0.0 < float(e) < 1.0 for e in eps):
            raise ValueError(f"clip_epsilon is one number or (low, high), each in (0, 1), got {clip_epsilon!r}")
        self.clip_epsilon_low, self.clip_epsilon_high = float(eps[0]), float(eps[1])
        self.kl_to_ref_coeff, self.advantage_eps, self.kl_delta_clamp = kl_to_ref_coeff, advantage_eps, kl_delta_clamp
        # The frozen reference: a detached copy, stored as buffers so no optimizer ever sees it; a frozen parameter
        # is shared, not copied (it cannot move while frozen).
        params = TensorDict.from_module(actor_network)
        self.share_frozen = share_frozen
        self.reference_params = TensorDictParams(params.apply(_reference_copy(share_frozen)), no_convert=True)
        self._reference_checked = False  # the first forward compares the actor's weights with the reference
        self.register_load_state_dict_post_hook(_reference_loaded)

    def select_out_keys(self, *out_keys: str) -> MultiIntentGRPOLoss:
        """Keep only ``out_keys`` in the output (TorchRL's ``LossModule`` API); an unknown key is a
        :class:`ValueError` naming the known ones, a former name (:data:`RENAMED_OUT_KEYS`) is read as its new one
        with a :class:`DeprecationWarning`."""
        chosen = []
        for key in out_keys:
            if key in RENAMED_OUT_KEYS:
                warnings.warn(
                    f"out key {key!r} is now {RENAMED_OUT_KEYS[key]!r} (TorchRL's GRPOLoss name)",
                    DeprecationWarning,
                    stacklevel=2,
                )
                key = RENAMED_OUT_KEYS[key]
            if key not in OUT_KEYS:
                raise ValueError(f"unknown out key {key!r}: the loss writes {list(OUT_KEYS)}")
            chosen.append(key)
        self.out_keys = chosen
        self._selected_out_keys = tuple(chosen)
        return self

    @property
    def kl_coef(self) -> float:
        """Deprecated: :attr:`kl_to_ref_coeff`."""
        warnings.warn("kl_coef is now kl_to_ref_coeff", DeprecationWarning, stacklevel=2)
        return self.kl_to_ref_coeff

    @property
    def clip_low(self) -> float:
        """Deprecated: :attr:`clip_epsilon_low`."""
        warnings.warn("clip_low is now clip_epsilon_low", DeprecationWarning, stacklevel=2)
        return self.clip_epsilon_low

    @property
    def clip_high(self) -> float:
        """Deprecated: :attr:`clip_epsilon_high`."""
        warnings.warn("clip_high is now clip_epsilon_high", DeprecationWarning, stacklevel=2)
        return self.clip_epsilon_high

    def _log_prob(self, td: TensorDictBase) -> torch.Tensor:
        lp = self.actor_network.get_dist(td).log_prob(td.get(self.tensor_keys.action))
        while lp.dim() > td.batch_dims:  # e.g. an Independent-less Normal over the action dims
            lp = lp.sum(-1)
        return lp

    @property
    def in_keys(self) -> list[NestedKey]:
        """Every key the loss reads: its tensor keys and the actor's inputs."""
        k = self.tensor_keys
        return [
            k.action,
            k.sample_log_prob,
            k.reward,
            k.advantage,
            k.group_id,
            k.zero_spread,
            *getattr(self.actor_network, "in_keys", []),
        ]

    @torch.no_grad()
    def refresh_reference(self) -> None:
        """Make the actor's current weights the frozen reference of the k3 penalty (e.g. per GRPO stage)."""
        self.reference_params.data.update_(TensorDict.from_module(self.actor_network).data)
        self._reference_checked = True

    @torch.no_grad()
    def _check_reference(self) -> None:
        self._reference_checked = True
        if self.kl_to_ref_coeff == 0:
            return
        current = TensorDict.from_module(self.actor_network).data
        same = all(
            torch.equal(a, b)
            for a, b in zip(current.values(True, True), self.reference_params.data.values(True, True), strict=True)
        )
        if not same:
            warnings.warn(
                "the actor's weights differ from the loss's frozen reference at its first call: weights loaded "
                "after the loss was built stay out of the reference (kl_to_ref then measures the distance to the "
                "weights at build time). Call loss.refresh_reference() after loading the starting weights, or "
                "build the loss after loading them",
                UserWarning,
                stacklevel=3,
            )

    def reference_log_prob(self, td: TensorDictBase) -> torch.Tensor:
        """log p_θ0 of the stored samples, computed as :meth:`forward` computes log p_θ (module doc), detached."""
        # Views of the frozen tensors that ask for gradients exactly where the actor's own tensors do (no copy):
        # autograd then takes the kernels the replay under θ takes — a frozen backbone stays frozen, a BatchNorm
        # buffer never asks. Nothing backpropagates into them, the result is detached.
        current = TensorDict.from_module(self.actor_network)
        params = self.reference_params.data.apply(_reference_view, current)
        with params.to_module(self.actor_network, preserve_module_state=False):
            return self._log_prob(td).detach()

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator: advantages are group-relative (or given)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        if not self._reference_checked:
            self._check_reference()
        td = squeeze_time(tensordict)
        if td.batch_dims < 1:
            raise ValueError("GRPO needs a batch [G, K] of grouped samples (or a flat batch with advantages)")
        old = td.get(self.tensor_keys.sample_log_prob, None)
        if old is None:
            raise KeyError(
                f"no stored log-prob {self.tensor_keys.sample_log_prob!r} in the batch; the rollout "
                "actor must write it (set_keys(sample_log_prob=...) to rename)"
            )
        if old.requires_grad:
            raise RuntimeError("the stored log-prob must not require grad")
        while old.dim() > td.batch_dims:  # per-dimension log-probs (a Normal without Independent): sum them
            old = old.sum(-1)
        if self.tensor_keys.advantage in td.keys(True):
            adv = td.get(self.tensor_keys.advantage)
            if tuple(adv.shape) != (*td.batch_size, 1):
                raise ValueError(
                    f"advantage {tuple(adv.shape)} for a batch {tuple(td.batch_size)}: advantages are [*, 1], "
                    "one per sample as TorchRL's estimators and GroupAdvantage write them (a [*] advantage "
                    "broadcasts against ClipPPOLoss's [*, 1] ratio into an [M, M] objective); unsqueeze(-1) it"
                )
            zero = td.get(self.tensor_keys.zero_spread, None)  # written beside it by GroupAdvantage
            zero = torch.zeros(td.batch_size, dtype=torch.bool, device=adv.device) if zero is None else zero
        else:
            if td.batch_dims == 1 and self.group_size is None and self.tensor_keys.group_id in td.keys(True):
                raise ValueError(
                    f"a flat batch {tuple(td.batch_size)} regrouped by {self.tensor_keys.group_id!r} here: give the "
                    "loss group_size=K so that a minibatch holding part of a group is refused (it would be "
                    "normalised on its own), or compute advantages before the replay buffer (GroupAdvantage)"
                )
            adv, zero = grouped_advantages(
                td,
                self.tensor_keys.reward,
                self.group_dim,
                self.tensor_keys.group_id,
                self.advantage_eps,
                group_size=self.group_size,
            )
            zero = sample_zero_spread(td, zero, self.group_dim, self.tensor_keys.group_id)
        adv = adv.reshape(td.batch_size).detach()
        active = ~zero.reshape(td.batch_size).to(adv.device)
        logp = self._log_prob(td)
        log_ratio = logp - old
        ratio = torch.exp(log_ratio)
        clipped = torch.clamp(ratio, 1 - self.clip_epsilon_low, 1 + self.clip_epsilon_high)
        surrogate = torch.where(active, torch.minimum(ratio * adv, clipped * adv), 0.0)
        loss_objective = -surrogate.mean()
        out = {"loss_objective": loss_objective}
        if self.kl_to_ref_coeff > 0:
            ref = self.reference_log_prob(td)
            delta = torch.clamp(ref - logp, -self.kl_delta_clamp, self.kl_delta_clamp)
            k3 = torch.exp(delta) - delta - 1
            out["loss_kl_to_ref"] = self.kl_to_ref_coeff * torch.where(active, k3, 0.0).mean()
            out["kl_to_ref"] = k3.mean().detach()  # over every sample: how far θ has moved from θ0
        else:
            out["loss_kl_to_ref"] = torch.zeros((), device=logp.device)
            out["kl_to_ref"] = torch.zeros((), device=logp.device)
        r = ratio.detach()
        n = r.numel()
        out.update(
            {
                "clip_fraction": ((r < 1 - self.clip_epsilon_low) | (r > 1 + self.clip_epsilon_high)).float().mean(),
                "ratio_mean": r.mean(),
                "ratio_std": r.std(unbiased=False) if n > 1 else torch.zeros(()),
                "ESS": (r.sum() ** 2 / (r.pow(2).sum() * n)).clamp(max=1.0),
                "kl_approx": (-log_ratio.detach()).mean(),
                "zero_spread_fraction": (~active).float().mean(),
                "advantage_abs_mean": adv.abs().mean(),
            }
        )
        out = TensorDict(out, batch_size=[])
        selected = getattr(self, "_selected_out_keys", None)
        return out if selected is None else out.select(*selected)
