"""The termination head p_hat_{t+i} = sigmoid(MLP(s_hat_{t+i})): does the episode end there?

Not in the paper (its imagined episodes have a fixed length); DreamerV3 and DIAMOND predict it
beside the reward. It answers, for every future step i = 1..H of a clip, the probability that the
episode TERMINATES during that step (collision or off-road, `StepStatus.terminated`; a time limit
or the route's end is a truncation and counts as "continues"), given that it had not ended before
(clips never reach past an episode's end, dataset.py).

- Input: the reward head's state feature s_hat (`RewardHead.inputs` without its last two columns):
  the state of the window of P+1 frames ending at future frame i, the frame on which a collision
  or the road's edge shows. Not the step's (Delta X, Delta Y), which the reward head also reads:
  an episode's last recorded step is shorter than a policy step (it ends at the final tick), so
  with the driven path as the trajectory a short Delta X gave the end away, a cue imagination
  never shows (its plans always advance dX = 1 m). Measured with an action-reading head
  (docs/world_model_training.md): held-out recall 0.92 with the driven path, 0.17 with the plan.
  With the internal fallback encoder the termination loss also trains that encoder, shared with
  the reward head; an external encoder stays frozen.
- Output: one logit per step; `torch.sigmoid` gives the probability. Trained with
  `termination_loss`, a binary cross-entropy whose `pos_weight` w (config.loss.termination_pos_weight)
  weighs up the rare terminal steps: one per terminated episode, against ~9 x 50 non-terminal
  (step, clip) pairs of the same episode (train_world_model: w = the square root of that ratio). The sigmoid
  is then the probability under classes reweighted by w; `calibrated_probability` undoes it
  (odds / w), `head_threshold` maps a calibrated threshold to the head's output.
- Data: the label of future step i is `BagSteps.terminated` of that step's row; the terminal row is
  the episode's final tick, whose frame the bridge publishes (dataset.py, `episode_ends=True`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .config import WorldModelConfig


class TerminationHead(nn.Module):
    """forward(states (B, H, state_dim): the first state_dim columns of RewardHead.inputs) -> logits (B, H)."""

    def __init__(self, cfg: WorldModelConfig):
        super().__init__()
        h = cfg.reward.hidden
        self.state_dim = cfg.reward.state_dim
        self.mlp = nn.Sequential(nn.Linear(cfg.reward.state_dim, h), nn.SiLU(), nn.Linear(h, h), nn.SiLU(),
                                 nn.Linear(h, 1))

    @property
    def output_bias(self) -> torch.Tensor:
        """The last layer's bias: the logit of a featureless input (set it to the base rate's)."""
        return self.mlp[-1].bias

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        if states.shape[-1] != self.state_dim:
            raise ValueError(f'termination head: states of width {states.shape[-1]}, expected {self.state_dim}')
        return self.mlp(states).squeeze(-1)


def termination_loss(logits: torch.Tensor, target: torch.Tensor, pos_weight: float) -> torch.Tensor:
    """Mean binary cross-entropy over (B, H) steps; terminal steps (target 1) weigh pos_weight."""
    if logits.shape != target.shape:
        raise ValueError(f'termination logits {tuple(logits.shape)} and targets {tuple(target.shape)} differ')
    w = torch.as_tensor(float(pos_weight), dtype=logits.dtype, device=logits.device)
    return F.binary_cross_entropy_with_logits(logits, target.to(logits.dtype), pos_weight=w)


def balanced_pos_weight(n_terminal: int, n_steps: int) -> float:
    """pos_weight that gives both classes the same total weight: non-terminal / terminal steps (1 if none)."""
    if n_terminal <= 0 or n_steps <= n_terminal:
        return 1.0
    return float(n_steps - n_terminal) / float(n_terminal)


def calibrated_probability(prob: torch.Tensor, pos_weight: float) -> torch.Tensor:
    """The head's sigmoid trained with pos_weight w -> the probability at the data's own class
    frequencies: the weighted loss multiplies the odds by w, so odds / w (p / (p + w (1 - p)))."""
    prob = torch.as_tensor(prob, dtype=torch.float64)
    return prob / (prob + float(pos_weight) * (1.0 - prob))


def head_threshold(calibrated: float, pos_weight: float) -> float:
    """The head-output threshold that stands for a calibrated probability threshold (inverse of
    calibrated_probability): w c / (1 - c + w c)."""
    c, w = float(calibrated), float(pos_weight)
    return w * c / (1.0 - c + w * c)


def classification_counts(prob: torch.Tensor, target: torch.Tensor, threshold: float = 0.5) -> dict[str, float]:
    """Confusion counts at `threshold` and precision / recall / balanced accuracy (NaN where undefined).

    prob, target: any matching shapes; target 1 = the episode terminated at that step."""
    pred = prob.flatten() >= threshold
    true = target.flatten() > 0.5
    tp, fp = int((pred & true).sum()), int((pred & ~true).sum())
    fn, tn = int((~pred & true).sum()), int((~pred & ~true).sum())
    nan = float('nan')
    precision = tp / (tp + fp) if tp + fp else nan
    recall = tp / (tp + fn) if tp + fn else nan
    specificity = tn / (tn + fp) if tn + fp else nan
    return {'tp': tp, 'fp': fp, 'fn': fn, 'tn': tn, 'precision': precision, 'recall': recall,
            'specificity': specificity, 'balanced_accuracy': (recall + specificity) / 2}
