"""The reference's own training run (its train.py, unchanged) on this machine's CPU, printing
each episode's reward terms as Gymnasium's info reports them (Reacher: reward_dist,
reward_ctrl) and, with --save, its networks at the end for plan_with.py.

Run from the reference's tree with the reference's venv (../shared/tools/ref-bench-setup.sh
makes both: .ref/gp-mbrl and .ref-venv):
  cd .ref/gp-mbrl && ../../.ref-venv/bin/python ../../scripts/reference/train_on_cpu.py \\
      configs/reacher.yaml 4 NA --save /tmp/ref4.pt
Its CSV goes where train.py writes it: ./results/<task>/metrics_gp_td_mpc_<KERNEL>_<SEED>.csv."""
import argparse

import cpu_shims  # noqa: F401  (first: the reference's tree on the path, its CPU shims)
import gymnasium as gym
import torch

p = argparse.ArgumentParser()
p.add_argument("config")
p.add_argument("seed", type=int)
p.add_argument("kernel")
p.add_argument("--save", help="torch.save the networks' state dicts here at the end")
p.add_argument("--threads", type=int, default=2)
args = p.parse_args()


class RewardTerms(gym.Wrapper):
    """Sums the info's reward_* terms over each episode and prints them at the next reset."""

    sums = None

    def reset(self, **kw):
        self.report()
        self.sums = {}
        return self.env.reset(**kw)

    def step(self, a):
        out = self.env.step(a)
        for k, v in out[4].items():
            if k.startswith("reward_"):
                self.sums[k] = self.sums.get(k, 0.0) + float(v)
        return out

    def report(self):
        if self.sums:
            print("TERMS " + " ".join(f"{k} {v:.4f}" for k, v in sorted(self.sums.items())), flush=True)


made = []
_make = gym.make
gym.make = lambda *a, **k: made.append(RewardTerms(_make(*a, **k))) or made[-1]

import agent  # noqa: E402  (after the gym.make wrapper)

agents = []
for cls in (agent.TDMPC, agent.GPTDMPC):
    def init(self, *a, _init=cls.__init__, **k):
        _init(self, *a, **k)
        agents.append(self)
    cls.__init__ = init

import train  # noqa: E402  (after the agents are recorded)

torch.set_num_threads(args.threads)
train.train(args.config, args.seed, args.kernel)
made[0].report()
if args.save:
    nets = ["dynamics_model", "rew_fn", "q1_net", "q2_net", "pi_net"]
    torch.save({n: getattr(agents[0], n).state_dict() for n in nets}, args.save)
    print("saved", args.save)
