"""Imagined ends per 100 steps for straight / hard-left / hard-right / random plans (docs/results.md):
    python scripts/diag/imagined_termination_rates.py WORLD_MODEL.pt BAGS_FOLDER"""
import sys, torch, numpy as np, time
from pathlib import Path
from i2d_world_model.checkpoint import load_any
from i2d_world_model.dataset import BagClipDataset
from i2d_world_model.imagination_policy_env import ImaginationEnvConfig, ImaginationPolicyEnv
from i2d_policy.actions import ActionSpace
torch.set_num_threads(2)
m = load_any(sys.argv[1]).eval()
wm = m.config
print('w', wm.loss.termination_pos_weight)
ctx = BagClipDataset(sys.argv[2], past_frames=wm.past_frames, horizon=wm.horizon, size=(64,64), trajectory='plan', episode_ends=True, pad_start=True)
asp = ActionSpace()
for mode in ('sample_head',):
  for name, bins_fn in [('straight', lambda n: np.full((n,9), asp.n_bins//2)), ('hard-left', lambda n: np.full((n,9), asp.n_bins-1)), ('hard-right', lambda n: np.zeros((n,9),int)), ('random', lambda n: np.random.randint(0, asp.n_bins, (n,9)))]:
    env = ImaginationPolicyEnv(m, ctx, 16, asp, ImaginationEnvConfig(episode_length=16, termination=mode), context_length=3, image_size=(64,64))
    env.reset(0); np.random.seed(0)
    ends=0; R=0; probs=[]
    with torch.no_grad():
      for t in range(32):
        o,r,te,tr,info = env.step(bins_fn(16)); ends += int(te.sum()); R += float(r.sum()); probs.append(info['termination_prob'])
    p = torch.stack(probs)
    print(mode, name, 'terminations per 100 steps', 100*ends/(16*32), 'mean reward', R/(16*32), 'head p mean', float(p.mean()))
