"""Per-keyframe SE(3) pose corrections optimised jointly with the field (paper Eq. 3 over ``T``).

A keyframe's refined pose is ``se3_exp(xi_k) @ T_k`` with ``T_k`` the tracker's pose (the prior) and
``xi_k = (omega, v)`` a learned twist, left-multiplied as the packet's pose covariances are defined.
"""

from __future__ import annotations

import torch
from torch import nn

from nerfslam.geometry.lie import se3_exp


class PoseCorrections(nn.Module):
    """Learned twists ``xi (K, 6)`` of ``K`` keyframes, initialised at zero (identity).

    Keyframes are appended with :meth:`grow`; the optimiser must then be told about the new
    parameter (see :meth:`grow`).
    """

    def __init__(self, device: torch.device | str = "cpu") -> None:
        super().__init__()
        self.twists = nn.Parameter(torch.zeros(0, 6, device=device))

    def __len__(self) -> int:
        return self.twists.shape[0]

    def grow(self, count: int, optimizer: torch.optim.Optimizer | None = None) -> None:
        """Append ``count`` zero twists; when ``optimizer`` (an Adam holding :attr:`twists` as its only
        parameter) is given, its moments are carried over to the enlarged parameter."""
        old = self.twists
        new = nn.Parameter(torch.cat([old.detach(), old.new_zeros(count, 6)]))
        if optimizer is not None:
            state = optimizer.state.pop(old, {})
            for key in ("exp_avg", "exp_avg_sq"):
                if key in state:
                    state[key] = torch.cat([state[key], state[key].new_zeros(count, 6)])
            optimizer.param_groups[0]["params"] = [new]
            if state:
                optimizer.state[new] = state
        self.twists = new

    @torch.no_grad()
    def reset(self, indices: torch.Tensor, optimizer: torch.optim.Optimizer | None = None) -> None:
        """Set the twists of keyframes ``indices (J,)`` back to zero, and their Adam moments."""
        self.twists[indices] = 0
        if optimizer is not None:
            for key, value in optimizer.state.get(self.twists, {}).items():
                if key in ("exp_avg", "exp_avg_sq"):
                    value[indices] = 0

    def forward(self, poses: torch.Tensor) -> torch.Tensor:
        """Refined camera-to-world poses ``(K, 4, 4)`` of the priors ``poses (K, 4, 4)``."""
        return se3_exp(self.twists) @ poses
