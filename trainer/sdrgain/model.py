"""GAIN generator and discriminator (paper: 8 FC ReLU layers, optional residual 4 + 8, sigmoid)."""

from __future__ import annotations

import torch
from torch import nn


class MLP(nn.Module):
    """Input [N, 2d] (data and mask, or imputed and hint) -> [N, d] in (0, 1)."""

    def __init__(self, d: int, hidden: int, layers: int = 8, residual: bool = False):
        super().__init__()
        if residual and layers < 8:
            raise ValueError("the residual sums layers 4 and 8: needs 8 layers")
        dims = [2 * d] + [hidden] * layers
        self.hidden = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.out = nn.Linear(hidden, d)
        self.residual = residual
        for lin in [*self.hidden, self.out]:
            nn.init.xavier_normal_(lin.weight)
            nn.init.zeros_(lin.bias)

    def forward(self, x: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
        h = torch.cat([x, m], dim=1)
        fourth = None
        for i, lin in enumerate(self.hidden):
            h = torch.relu(lin(h))
            if i == 3:
                fourth = h
        if self.residual:
            h = h + fourth
        return torch.sigmoid(self.out(h))

    def l1(self, reduction: str = "sum") -> torch.Tensor:
        """L1 penalty of the weights (not biases): the paper's sum, or the mean."""
        ws = [lin.weight for lin in [*self.hidden, self.out]]
        total = sum(w.abs().sum() for w in ws)
        if reduction == "sum":
            return total
        return total / sum(w.numel() for w in ws)


class ColumnScale(nn.Module):
    """Fixed per-entry affine map of the contract's normalized space onto GAIN's [0, 1] data space.

    The per-pose normalization leaves each entry with a small spread (std ~ 0.03); GAIN's losses
    and its sigmoid output expect data spread over [0, 1] (its reference code min-max scales each
    column over the training set). The constants come from training data only.
    """

    def __init__(self, lo, hi):
        super().__init__()
        self.register_buffer("lo", torch.as_tensor(lo, dtype=torch.float32))
        self.register_buffer("width", torch.as_tensor(hi, dtype=torch.float32) - self.lo)

    def to_unit(self, v: torch.Tensor) -> torch.Tensor:
        return (v - self.lo) / self.width

    def from_unit(self, u: torch.Tensor) -> torch.Tensor:
        return u * self.width + self.lo


class Served(nn.Module):
    """What is exported (CONTRACT.md section 5): contract-normalized values and mask in, the
    generator's output for every entry out, in the same space."""

    def __init__(self, generator: MLP, scale: ColumnScale, fill: float):
        super().__init__()
        self.generator = generator
        self.scale = scale
        self.fill = fill

    def forward(self, values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        x = self.scale.to_unit(values) * mask + self.fill * (1.0 - mask)
        return self.scale.from_unit(self.generator(x, mask))


class Folded(nn.Module):
    """The exported form of `Served`: the same function with the column scale and the fill folded
    into the generator's first layer. ONNX Runtime pays a fixed cost per graph node and run
    (about 0.4 us at batch 1), and the fold removes five of the nineteen nodes.

    With x = to_unit(v)*m + fill*(1 - m) = (v*m)/width + m*(-lo/width - fill) + fill, the first
    layer W [x, m] + b equals W' [v*m, m] + b' with W'_x = W_x / width,
    W'_m = W_m + W_x * (-lo/width - fill) and b' = b + fill * W_x 1.
    """

    def __init__(self, served: Served):
        super().__init__()
        g = served.generator
        lo, width, fill = served.scale.lo, served.scale.width, float(served.fill)
        d = lo.numel()
        first = g.hidden[0]
        with torch.no_grad():
            wx, wm = first.weight[:, :d], first.weight[:, d:]
            self.first = nn.Linear(2 * d, first.out_features)
            self.first.weight.copy_(torch.cat([wx / width, wm + wx * (-lo / width - fill)], dim=1))
            self.first.bias.copy_(first.bias + fill * wx.sum(dim=1))
        self.rest = nn.ModuleList(list(g.hidden[1:]))
        self.out = g.out
        self.residual = g.residual
        self.register_buffer("lo", lo.clone())
        self.register_buffer("width", width.clone())

    @staticmethod
    def from_state(state: dict, residual: bool) -> "Folded":
        """A `Folded` module with the weights of an exported folded graph (its initializers are
        this module's state dict), for `reexport`."""
        f = Folded.__new__(Folded)
        nn.Module.__init__(f)
        linear = lambda k: nn.Linear(state[f"{k}.weight"].shape[1], state[f"{k}.weight"].shape[0])  # noqa: E731
        f.first = linear("first")
        f.rest = nn.ModuleList(linear(f"rest.{i}") for i in range(sum(k.startswith("rest.") for k in state) // 2))
        f.out = linear("out")
        f.residual = residual
        f.register_buffer("lo", state["lo"].clone())
        f.register_buffer("width", state["width"].clone())
        f.load_state_dict(state)
        return f

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """`features` = [values·mask, mask] (export.pack): the exported graph's one input."""
        h = torch.relu(self.first(features))
        fourth = None
        for i, lin in enumerate(self.rest, start=1):
            h = torch.relu(lin(h))
            if i == 3:
                fourth = h
        if self.residual:
            h = h + fourth
        return torch.sigmoid(self.out(h)) * self.width + self.lo
