"""An oracle for the latency diagnosis: a corrected policy whose corrections are the true
ones, not the student's.

    spec = policy_spec(cfg, "full")   # with deploy.oracle = force | delay | both: PolicySpec.oracle
    policy = build_policy(spec)     # an OraclePolicy; its trials are labelled "full:oracle_<which>"

At each student query (started at t_s, paired with reference k) the true corrections are the
targets' definition computed live in the simulator: the teacher re-queried from the reference's
prefix E_k and noise eps_k at the current state S_t, conditioned on the wrench history F_t and in
its agnostic mode (one batched call, TemporalTeacher.sample_pair), then dF = P(cond) - P(ref) and
dD = P(ref) - P(A_k^ref(t_j)) + Gamma_j(S_t, S_k) (fdl.targets.paired), at the query's own step
times. `oracle` names which are true; the others stay the student's. With both true the composed
command is the conditioned teacher's fresh chunk at S_t (before clipping), so an oracle that fails
at a latency says the composition rule fails there, and one that holds says the learned student is
the weak link. `observe` replaces nothing: the policy executes the student's corrections and keeps,
per query, the cache age, the learned and the true corrections (OraclePolicy.observed, binned by
fdl.analysis.age_accuracy). A diagnostic, not a method of record: fdl.evaluate.records refuses
its evaluations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from fdl.config.schema import ORACLES
from fdl.deploy.inputs import stack_rows, state_vector
from fdl.deploy.policy import Policy
from fdl.models.prefix import Prefix
from fdl.targets.paired import alignment, delay_target, force_target


@dataclass(frozen=True)
class Observation:
    """One student query seen by an `observe` oracle: its cache age t_s - t_k (s) and the learned
    and true (dF, dD), each (K, 9A) in the student's normalized output coordinates."""

    cache_age_s: float
    learned: tuple[torch.Tensor, torch.Tensor]
    true: tuple[torch.Tensor, torch.Tensor]


class OraclePolicy(Policy):
    """A Policy (same arguments, plus `oracle`) whose named corrections are the true ones
    (see the module doc)."""

    def __init__(self, *args, oracle: str, **kwargs):
        super().__init__(*args, **kwargs)
        if oracle not in ORACLES:
            raise ValueError(f"oracle must be one of {ORACLES}, got {oracle!r}")
        if (
            not self.uses_student
            or self.reference_mode != "agnostic"
            or self.executor.config.prediction != "corrections"
        ):
            raise ValueError(
                f"method {self.name!r}: an oracle replaces the force and delay corrections of an "
                "agnostic reference (ForceDelta and its execution ablations)"
            )
        self.oracle = oracle

    def reset(self, seed: int | None = None) -> None:
        """A new episode: also forget the observations (`observe`)."""
        super().reset(seed)
        self.observed: list[Observation] = []

    @torch.no_grad()
    def true_corrections(self, queries: list[tuple]) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """(dF, dD) (1, K, 9A) of each (query, obs, history), from the teacher re-queried live."""
        refs = [q.reference for q, _, _ in queries]
        if any(r.noise is None or r.context is None for r in refs):
            raise RuntimeError(
                "an oracle needs each reference's prefix and noise (Reference.context, .noise)"
            )
        on, norm, n_arms, k = (
            self.device,
            self.normalizer,
            self.n_arms,
            self.executor.config.k_steps,
        )
        prefix = Prefix.cat([r.context for r in refs]) if len(refs) > 1 else refs[0].context
        prefix = Prefix(prefix.tokens.to(on), prefix.mask.to(on))
        eps = stack_rows([r.noise for r in refs]).to(on)
        state = norm.normalize_states(stack_rows([state_vector(obs) for _, obs, _ in queries]))
        raw = [history.raw(q.start_time) for q, _, history in queries]
        values, mask = (torch.from_numpy(np.stack([r[i] for r in raw])) for i in range(2))
        force = norm.normalize_wrench_history(values, mask)
        cond, ref = self.teacher.sample_pair(prefix, state.to(on), (force.to(on), mask.to(on)), eps)
        cond, ref = cond[:, :k].cpu(), ref[:, :k].cpu()
        pose_index = self.teacher.pose_index.cpu()
        now = tuple(
            torch.from_numpy(np.stack([np.asarray(obs[key], np.float64) for _, obs, _ in queries]))
            for key in ("tcp_pos", "tcp_rot")
        )
        then = tuple(
            torch.stack([getattr(r, key) for r in refs]) for key in ("state_pos", "state_rot")
        )
        gamma = alignment(ref, norm, n_arms, pose_index, now, then)
        steps = torch.stack([q.reference_steps for q, _, _ in queries]).to(ref.dtype)
        d_force, d_delay = (
            force_target(cond, ref, pose_index),
            delay_target(ref, steps, gamma, pose_index),
        )
        return [(d_force[i : i + 1], d_delay[i : i + 1]) for i in range(len(queries))]

    def correct_batch(
        self, policies: list[Policy], queries: list[tuple]
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The student's corrections with the oracle's in place of those it names."""
        true = self.true_corrections(queries)
        if self.oracle == "both":
            return true
        learned = super().correct_batch(policies, queries)
        if self.oracle == "observe":
            for p, (q, _, _), t, s in zip(policies, queries, true, learned, strict=True):
                age = float(q.start_time - q.reference.query_time)
                p.observed.append(Observation(age, (s[0][0], s[1][0]), (t[0][0], t[1][0])))
            return learned
        pick = 0 if self.oracle == "force" else 1
        return [
            tuple(t[j] if j == pick else s[j] for j in range(2))
            for t, s in zip(true, learned, strict=True)
        ]
