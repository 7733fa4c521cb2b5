"""The reference's own planner (agent.TDMPC.plan, train mode) driving a closed-loop episode
with gpmpc's networks, any of them replaced by the reference's: which network makes two
runs plan differently. Prints, per noise draw, the episode reward, its info reward terms and
the Reacher distance at step 18.

  NETWORKS: an exported gpmpc model (`sim-bridge run ... --export FILE`, safetensors,
            PyTorch's layout); REFERENCE: train_on_cpu.py --save's file; TAKE: comma-separated
            dyn, rew, q, pi to take from REFERENCE (or none).
Run from the reference's tree with the reference's venv (see train_on_cpu.py beside this file):
  cd .ref/gp-mbrl && ../../.ref-venv/bin/python ../../scripts/reference/plan_with.py \\
      configs/reacher.yaml 4 /tmp/m4.model /tmp/ref4.pt q --draws 3"""
import argparse

import cpu_shims  # noqa: F401  (first: the reference's tree on the path, its CPU shims)
import gymnasium as gym
import numpy as np
import torch
from omegaconf import OmegaConf

import utils
from agent import TDMPC

import safetensors_io

p = argparse.ArgumentParser()
p.add_argument("config")
p.add_argument("seed", type=int)
p.add_argument("networks")
p.add_argument("reference")
p.add_argument("take")
p.add_argument("--draws", type=int, default=3)
p.add_argument("--step", type=int, default=1000, help="the planning step (past the std schedule: floor 0.05)")
args = p.parse_args()


cfg = OmegaConf.load(args.config)
cfg.kernel = "NA"
env = gym.make(cfg.task)
cfg.obs_dim, cfg.action_dim = env.observation_space.shape[0], env.action_space.shape[0]
cfg.action_lower_bound, cfg.action_upper_bound = env.action_space.low.tolist(), env.action_space.high.tolist()
torch.manual_seed(0)
np.random.seed(0)
agent = TDMPC(cfg)

ours = {k: torch.from_numpy(v) for k, v in safetensors_io.read(args.networks).items()}


def load_mlp(m, name):
    for layer, fc in enumerate([m.fc1, m.fc2, m.fc3]):
        fc.weight.data.copy_(ours[f"{name}.{layer}.weight"])
        fc.bias.data.copy_(ours[f"{name}.{layer}.bias"])


load_mlp(agent.dynamics_model, "dynamics")
load_mlp(agent.rew_fn, "reward")
load_mlp(agent.pi_net.mlp, "policy")
for q, name in [(agent.q1_net, "q1"), (agent.q2_net, "q2")]:
    load_mlp(q, name)
    q.ln1.weight.data.copy_(ours[f"{name}.0.ln.weight"])
    q.ln1.bias.data.copy_(ours[f"{name}.0.ln.bias"])
theirs = torch.load(args.reference)
nets = {"dyn": ["dynamics_model"], "rew": ["rew_fn"], "q": ["q1_net", "q2_net"], "pi": ["pi_net"]}
take = [t for t in args.take.split(",") if t != "none"]
for t in take:
    for n in nets[t]:
        getattr(agent, n).load_state_dict(theirs[n])
agent.std = utils.linear_schedule(cfg.std_schedule, args.step)
print(f"networks: ours, {', '.join(take) or 'nothing'} from the reference; floor {agent.std}")
length = int(eval(str(cfg.episode_length)))
for draw in range(args.draws):
    torch.manual_seed(100 + draw)
    np.random.seed(100 + draw)
    obs, _ = env.reset(seed=args.seed)
    total, terms, dist = 0.0, {}, []
    with torch.no_grad():
        for t in range(length):
            obs, r, _, _, info = env.step(agent.plan(obs, step=args.step, t0=(t == 0)).cpu().numpy())
            total += r
            for k, v in info.items():
                if k.startswith("reward_"):
                    terms[k] = terms.get(k, 0.0) + float(v)
            dist.append(-float(info.get("reward_dist", float("nan"))))
    at18 = f" distance at step 18 {dist[17]:.3f}" if len(dist) >= 18 else ""
    print(f"draw {draw}: reward {total:.3f} " + " ".join(f"{k} {v:.3f}" for k, v in sorted(terms.items())) + at18, flush=True)
