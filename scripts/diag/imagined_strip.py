"""Sixteen imagined steps from one recorded context under straight / left / right plans, as a picture
(docs/img/results/imagined_16_steps_*.png): python scripts/diag/imagined_strip.py WORLD_MODEL.pt BAGS_FOLDER OUT.png"""
import sys, torch, numpy as np
from PIL import Image
from i2d_world_model.checkpoint import load_any
from i2d_world_model.dataset import BagClipDataset
from i2d_world_model.imagination_policy_env import ImaginationEnvConfig, ImaginationPolicyEnv
from i2d_policy.actions import ActionSpace
torch.set_num_threads(1)
m = load_any(sys.argv[1]).eval(); wm = m.config
ctx = BagClipDataset(sys.argv[2], past_frames=wm.past_frames, horizon=wm.horizon, size=(64,64), trajectory='plan', episode_ends=True, pad_start=True)
asp = ActionSpace()
rows=[]; n=3
env = ImaginationPolicyEnv(m, ctx, n, asp, ImaginationEnvConfig(episode_length=1000, termination='threshold', termination_threshold=1.0), context_length=3, image_size=(64,64))
obs = env.reset(11)
# same context for all three rows
for i in range(1, n):
    env._context[i] = env._context[0]; env._imagination.restart(i, env._context_frames(env._context[0]))
obs = env._view(env._imagination.window)
mid = asp.n_bins//2
plans = np.stack([np.full(9, mid), np.full(9, mid+2), np.full(9, mid-2)])
frames=[[obs[i,-1].permute(1,2,0).numpy()] for i in range(n)]; probs=[[] for _ in range(n)]
with torch.no_grad():
    for t in range(16):
        o,r,te,tr,info = env.step(plans)
        for i in range(n):
            frames[i].append(o[i,-1].permute(1,2,0).numpy()); probs[i].append(round(float(info['termination_prob'][i]),3))
grid = np.concatenate([np.concatenate(f, 1) for f in frames], 0)
Image.fromarray(grid).resize((grid.shape[1]*2, grid.shape[0]*2), Image.NEAREST).save(sys.argv[3])
for name, p in zip(['straight','left(+2)','right(-2)'], probs): print(name, p)
print('bins', plans[:,0], 'waypoint y at k=9', [float(asp.bins_to_waypoints(plans)[i,-1,1]) for i in range(3)])
