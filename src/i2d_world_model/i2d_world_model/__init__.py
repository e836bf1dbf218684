"""DiffDreamer: the video-diffusion world model, its training from rosbags, and the imagination service.

ROS-free core (torch in, torch out; imported by the node and the training code):
    config.py            typed dataclass configs and the tiny/default/large/latent/tiny_latent presets
    fourier.py           NeRF-style Fourier embedding of the (H, 2) trajectory
    video_unet.py        the denoiser network (per-frame ResBlocks + temporal layers, AdaGN conditioning)
    edm.py               EDM preconditioning (Denoiser), training noise, few-step Euler/Heun sampler
    losses.py            L_diffusion, L_dynamics, L_structure (Vista), L_r, L_term, world_model_loss
    reward_head.py       r_hat = MLP(s_hat, a) over the state encoder's windows
    termination_head.py  p_hat = sigmoid(MLP(s_hat)): does the episode terminate in a step (not in the paper)
    world_model.py       DiffDreamer: loss(batch), imagine(context, trajectory, seed), save/load
    autoregressive.py    one-step autoregressive baseline with the same interface
    frame_autoencoder.py the latent model's frozen frame autoencoder (3x64x64 <-> 8x16x16) and its trainer
    latent_world_model.py LatentWorldModel: one latent frame per denoiser call, context on channels (issue 11)
    imagination_env.py   gym-like batched reset()/step() over a world model, for PPO
    imagination_policy_env.py  the DPA trainer's PolicyEnv protocol over imagination (ImaginationPolicyEnv)
    checkpoint.py        atomic save, weights_only load, compatibility checks, load_any (by stored kind)
    bench.py             `python -m i2d_world_model.bench`: parameters, latency, train-step cost
    bench_imagination.py `python -m i2d_world_model.bench_imagination`: imagined policy steps/s against
                         SimPolicyEnv's in one alternating run, and where an imagined step's time goes
"""
