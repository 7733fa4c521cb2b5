"""Runs the reference (github hanyang-hu/gp-mbrl) on a machine without CUDA, changing nothing
else: its PolicyNet moves its bounds with `.to(0)` and its ReplayBuffer calls `.cuda()`. The
same two shims as ../shared/tools/ref_bench.py. Import it before anything of the reference's:
it also puts the current directory (the reference's tree) first on the import path."""
import os
import sys

sys.path.insert(0, os.getcwd())
import torch  # noqa: E402

import utils  # noqa: E402  (the reference's utils.py)

if not torch.cuda.is_available():
    torch.Tensor.cuda = lambda self, *a, **k: self
    _policy_init = utils.PolicyNet.__init__

    def _policy_init_cpu(self, *a, **k):
        to = torch.Tensor.to

        def to_cpu(t, *args, **kw):
            if args and isinstance(args[0], int) and not isinstance(args[0], bool):
                args = ("cpu",) + args[1:]
            return to(t, *args, **kw)

        torch.Tensor.to = to_cpu
        try:
            _policy_init(self, *a, **k)
        finally:
            torch.Tensor.to = to

    utils.PolicyNet.__init__ = _policy_init_cpu
