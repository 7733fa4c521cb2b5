"""One world-model update, the reference's (agent.TDMPC.update) beside gpmpc's, from the same
weights on the same batches: the clipped gradients (Adam's first moment after the first step),
the weights after K steps and the new priorities, per tensor as the largest difference relative
to the reference's largest entry. Exits 1 where a gradient's or the priorities' exceeds
--tolerance.

The batches come from the reference's own ReplayBuffer (its prioritized sampling, with random
priorities so the importance weights are not all 1) over episodes of the reference's policy plus
noise; the target Qs are the Qs moved by 1% noise, so a mix-up of the two shows. The policy noise
(min_std) is off on both sides, since the two cannot share its draws. Rounding differences grow
with the updates (Adam divides each gradient entry by its own size): compare a few.

  cargo build --release -p gpmpc-server --example update_parity
  cd .ref/gp-mbrl && ../../.ref-venv/bin/python ../../scripts/reference/update_parity.py \\
      configs/reacher.yaml --weights /tmp/ref4.pt --updates 10
WEIGHTS is train_on_cpu.py --save's file (default: the reference's initial networks). With
--separate gpmpc's side runs the report's separate loss terms (`training.summed_losses = false`)."""
import argparse
import json
import os
import subprocess
import sys
import tempfile

import cpu_shims  # noqa: F401  (first: the reference's tree on the path, its CPU shims)
import gymnasium as gym
import numpy as np
import torch
from omegaconf import OmegaConf

import utils
from agent import TDMPC

import safetensors_io

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
p = argparse.ArgumentParser()
p.add_argument("config")
p.add_argument("--weights")
p.add_argument("--updates", type=int, default=1)
p.add_argument("--episodes", type=int, default=12)
p.add_argument("--separate", action="store_true")
p.add_argument("--tolerance", type=float, default=1e-3)
p.add_argument("--ours", default=os.path.join(ROOT, "target", "release", "examples", "update_parity"))
args = p.parse_args()


torch.manual_seed(0)
np.random.seed(0)
cfg = OmegaConf.load(args.config)
cfg.kernel = "NA"
cfg.min_std = 0.0
env = gym.make(cfg.task)
cfg.obs_dim, cfg.action_dim = env.observation_space.shape[0], env.action_space.shape[0]
cfg.action_lower_bound, cfg.action_upper_bound = env.action_space.low.tolist(), env.action_space.high.tolist()
if cfg.action_lower_bound != [-1.0] * cfg.action_dim or cfg.action_upper_bound != [1.0] * cfg.action_dim:
    # The reference's policy spans the env's box while its losses clamp its noisy actions into
    # [-1, 1]; gpmpc's policy spans the session's box, [-1, 1] under the reference protocol.
    sys.exit(f"{cfg.task}'s action box is not [-1, 1]: the two policies' ranges differ (Reacher, Swimmer, HalfCheetah compare)")
agent = TDMPC(cfg)
buffer = utils.ReplayBuffer(cfg)
if args.weights:
    saved = torch.load(args.weights)
    for n in ["dynamics_model", "rew_fn", "q1_net", "q2_net", "pi_net"]:
        getattr(agent, n).load_state_dict(saved[n])
for q, target in [(agent.q1_net, agent.q1_target), (agent.q2_net, agent.q2_target)]:
    target.load_state_dict(q.state_dict())
    with torch.no_grad():
        for t in target.parameters():
            t.add_(0.01 * torch.randn_like(t))
low, high = torch.tensor(cfg.action_lower_bound), torch.tensor(cfg.action_upper_bound)
for e in range(args.episodes):
    obs, _ = env.reset(seed=e)
    episode = utils.Episode(cfg, obs)
    while not episode.done:
        with torch.no_grad():
            a = agent.pi_net(torch.tensor(obs, dtype=torch.float32)) + 0.3 * torch.randn(cfg.action_dim)
        a = torch.maximum(torch.minimum(a, high), low)
        obs, r, _, _, _ = env.step(a.numpy())
        episode += (obs, a, r, False)
    buffer += episode
buffer._priorities[:buffer.idx] *= torch.rand(buffer.idx)
batches = [buffer.sample() for _ in range(args.updates)]


def networks():
    out = {}
    nets = [("dynamics", agent.dynamics_model), ("reward", agent.rew_fn), ("q1", agent.q1_net), ("q2", agent.q2_net),
            ("policy", agent.pi_net.mlp), ("q1_target", agent.q1_target), ("q2_target", agent.q2_target)]
    for name, m in nets:
        for l, fc in enumerate([m.fc1, m.fc2, m.fc3]):
            out[f"{name}.{l}.weight"], out[f"{name}.{l}.bias"] = fc.weight.detach().clone(), fc.bias.detach().clone()
        if hasattr(m, "ln1"):
            out[f"{name}.ln.weight"], out[f"{name}.ln.bias"] = m.ln1.weight.detach().clone(), m.ln1.bias.detach().clone()
    return out


start = networks()
H = cfg.horizon
for k, (obs, next_obs, action, reward, _, weights) in enumerate(batches):
    start[f"batch{k}.obs"] = torch.cat([obs[None], next_obs[:H]], 0)
    start[f"batch{k}.actions"] = action[:H]
    start[f"batch{k}.rewards"] = reward[:H, :, 0]
    start[f"batch{k}.weights"] = weights
settings = {k: float(cfg[k]) for k in ["discount", "min_std", "tau", "rho", "reward_coef", "value_coef", "consistency_coef", "grad_clip_norm"]}
settings.update(learning_rate=float(cfg.lr), summed_losses=not args.separate)
tmp = tempfile.mkdtemp()
start_path, ours_path = os.path.join(tmp, "start.safetensors"), os.path.join(tmp, "ours.safetensors")
safetensors_io.write(start, start_path, {"settings": json.dumps(settings)})


class Batches:
    """The sampled batches in order, as the reference's update asks its buffer for them."""
    k, priorities = 0, []

    def sample(self):
        self.k += 1
        return batches[self.k - 1]

    def update_priorities(self, idxs, priorities):
        self.priorities.append(priorities.clone())


fed = Batches()
for k in range(args.updates):
    losses = agent.update(fed, 100)
    print(f"reference update {k}: " + ", ".join(f"{n} {v:.6g}" for n, v in losses.items()))
theirs = {k: v.numpy().astype(np.float64) for k, v in networks().items()}
for name, m in [("dynamics", agent.dynamics_model), ("reward", agent.rew_fn), ("q1", agent.q1_net), ("q2", agent.q2_net),
                ("policy", agent.pi_net.mlp)]:
    opt = agent.pi_optim if name == "policy" else agent.optim
    for l, fc in enumerate([m.fc1, m.fc2, m.fc3]):
        for part in ["weight", "bias"]:
            theirs[f"optim.{name}.exp_avg.{l}.{part}"] = opt.state[getattr(fc, part)]["exp_avg"].numpy().astype(np.float64)
for k, pr in enumerate(fed.priorities):
    theirs[f"priorities{k}"] = pr.numpy().astype(np.float64)
subprocess.run([args.ours, start_path, ours_path], check=True)
ours = {k: v.astype(np.float64) for k, v in safetensors_io.read(ours_path).items()}
before = {k: v.numpy().astype(np.float64) for k, v in start.items()}

worst = {}
for name, b in sorted(theirs.items()):
    a = ours[name]
    if name in before:  # weights: compare the change the updates made
        a, b = a - before[name], b - before[name]
    err = np.abs(a - b).max() / max(np.abs(b).max(), 1e-30)
    group = name.split(".")[0] if not name.startswith("optim.") else "gradient of " + name.split(".")[1]
    group = "priorities" if name.startswith("priorities") else group
    worst[group] = max(worst.get(group, (0.0, name)), (err, name))
print(f"{args.updates} update(s), {'separate' if args.separate else 'summed'} losses on gpmpc's side; largest relative difference:")
for group, (err, name) in sorted(worst.items()):
    print(f"  {group:22s} {err:.2e}  ({name})")
# The gradients and priorities define the update. The weights' changes are shown but not judged:
# Adam's first step moves each weight by lr·g/(|g| + 1e-8), so an entry whose gradient is near
# 1e-8 flips with its rounding.
judged = [e for g, (e, _) in worst.items() if g.startswith("gradient") or g == "priorities"]
sys.exit(0 if max(judged) <= args.tolerance else 1)
