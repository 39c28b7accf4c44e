"""The likelihood of real molecules under a model: each validation molecule's canonical
action sequence, teacher-forced with the returns it actually reaches, scored step by step
under the model (masked by the grammar, temperature 1). Calibration records the least likely
step of each (``metadata.sampling.validation_min_step_loglik``), and ``generate.py
--reject_unlikely`` rejects a compound whose least likely step is less likely than that of
all but a small quantile of real molecules: the analogue of a SMILES model discarding
invalid strings.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from dt.generate.policy import Policy
from dt.mdp.grammar import GrammarError
from dt.mdp.scorer import Scorer
from dt.mdp.step import replay

__all__ = ["loglik_threshold", "molecule_logliks"]


@torch.no_grad()
def molecule_logliks(policy: Policy, smiles: Sequence[str], scorer: Scorer,
                     guidance: float | None = None, returns: np.ndarray | None = None,
                     bar: tqdm | None = None) -> np.ndarray:
    """[n, 2] (sum, least likely step) of the log-likelihood of each molecule's canonical
    action sequence under the model, teacher-forced with the returns it actually reaches,
    masked by the grammar at every step, at temperature 1 (as ``Rollout.loglik`` and
    ``Rollout.min_step_loglik`` are).

    The states, masks and rewards are the edit MDP's replay of the actions
    (:func:`dt.mdp.step.replay`, as the datasets hold them, in the model's reward forms).
    ``returns`` [n, K], the molecules' logged returns, give a measured objective its value (a
    terminal reward, as in the datasets); without them its return-to-go is 0. Molecules the
    grammar cannot encode are skipped, and so are those a failed score ends early (a state
    RDKit rejects, a NaN score; a NaN logged value of a measured objective). ``bar``, if
    given, advances by one a molecule."""
    objectives = policy.objectives
    measured = objectives.measured()  # [K]
    grammar, spec, model = policy.grammar, policy.spec, policy.model
    out = []
    for i, smi in enumerate(smiles):
        if bar is not None:
            bar.update(1)
        try:
            actions = grammar.encode(smi)[0]
            value = (np.asarray(returns[i], dtype=np.float64) if returns is not None
                     else np.zeros(len(objectives)))
            ep = replay(grammar, actions, scorer, objectives,
                        value if measured.any() else None, masks=True)
        except (GrammarError, ValueError):  # not encodable; a measured value missing
            continue
        if ep.ended is not None:
            continue
        rtg = np.flip(np.cumsum(np.flip(ep.rewards, 0), 0), 0)  # [T, K] R̂_t
        inputs = {
            "returns_to_go": torch.from_numpy(spec.scale_returns(rtg)).float()[None],
            "states": torch.from_numpy(spec.normalize_states(ep.states))[None],
            "actions": torch.tensor(actions)[None],
            "timesteps": torch.arange(len(actions))[None],
        }
        logits = model(**inputs).logits[0]
        if guidance is not None:
            uncond = model(**inputs, drop_returns=torch.ones(1, dtype=torch.bool)).logits[0]
            logits = uncond + guidance * (logits - uncond)
        masked = logits.float().masked_fill(~torch.from_numpy(ep.masks), float("-inf"))
        ll = masked.log_softmax(-1).gather(1, torch.tensor(actions)[:, None])[:, 0].numpy()
        out.append((float(ll.sum()), float(ll.min())))
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


def loglik_threshold(policy: Policy, quantile: float) -> float | None:
    """The least-likely-step log-likelihood that all but ``quantile`` of the validation
    molecules reach (None when the checkpoint has no record: calibrate it first)."""
    values = policy.metadata.get("sampling", {}).get("validation_min_step_loglik")
    if not values:
        return None
    return float(np.quantile(np.asarray(values), quantile))
