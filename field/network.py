"""A field network: an input encoding followed by an MLP with one logit out (positive = collision).

The reusable fields (:mod:`field.pair`, :mod:`field.map_field`) are instances of
:class:`FieldNetwork` with their own encoding; the kernels and both CasADi exports handle any of
them. Saved as a plain dict (``weights_only=True`` loadable) with the encoding's kind and config.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from field.activations import get_activation
from field.encodings import Encoding, encoding_from_config

FILE_FORMAT = "field.FieldNetwork/1"


class FieldNetwork(nn.Module):
    """``encoding`` then ``len(hidden)`` hidden layers of ``activation``, then a linear logit.

    Args:
        encoding: an :class:`field.encodings.Encoding` (owned by the network from now on).
        activation: name in ``field.activations.ACTIVATIONS``.
        hidden: widths of the hidden layers.
        seed: seed of the MLP's weight initialisation (uniform +-1/sqrt(fan_in), as torch's).
    """

    def __init__(
        self,
        encoding: Encoding,
        activation: str = "softplus",
        hidden: tuple[int, ...] = (64, 64, 64),
        seed: int = 0,
    ):
        super().__init__()
        if not isinstance(encoding, Encoding):
            raise TypeError(f"encoding must be a field.encodings.Encoding, got {type(encoding).__name__}")
        self.act = get_activation(activation)
        hidden = tuple(int(h) for h in hidden)
        if not hidden or min(hidden) < 1:
            raise ValueError(f"hidden must be a non-empty tuple of positive widths, got {hidden}")
        self.encoding = encoding
        self.net_config = {"activation": activation, "hidden": list(hidden), "seed": int(seed)}
        widths = (encoding.n_features, *hidden)
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:], strict=True))
        self.out = nn.Linear(hidden[-1], 1)
        gen = torch.Generator().manual_seed(int(seed))
        with torch.no_grad():
            for lin in (*self.layers, self.out):
                bound = 1 / math.sqrt(lin.in_features)
                lin.weight.copy_((torch.rand(lin.weight.shape, generator=gen) * 2 - 1) * bound)
                lin.bias.copy_((torch.rand(lin.bias.shape, generator=gen) * 2 - 1) * bound)

    @property
    def n_in(self) -> int:
        return self.encoding.n_in

    @property
    def input_names(self) -> tuple[str, ...]:
        return self.encoding.input_names

    @property
    def config(self) -> dict[str, Any]:
        return {"encoding": {"kind": self.encoding.kind, **self.encoding.config}, **self.net_config}

    def input_box(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)`` of the inputs the field is meant for (see the encoding)."""
        return self.encoding.input_box()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(K, n_in)`` inputs -> ``(K,)`` logits."""
        h = self.encoding(x).to(self.out.weight.dtype)
        for lin in self.layers:
            h = self.act.torch_fn(lin(h))
        return self.out(h)[:, 0]

    def predict(self, x) -> np.ndarray:
        """Logits ``(K,)`` of a numpy ``(K, n_in)`` array, without autograd."""
        with torch.no_grad():
            return self(torch.as_tensor(np.asarray(x, dtype=np.float64))).double().numpy()


def network_blob(model: FieldNetwork, meta: dict | None = None) -> dict:
    """The plain dict :func:`save_network` writes: format, class name, config, weights, ``meta``."""
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    return {
        "format": FILE_FORMAT,
        "class": type(model).__name__,
        "config": model.config,
        "state_dict": state,
        "meta": dict(meta or {}),
    }


def save_network(model: FieldNetwork, path: str | Path, meta: dict | None = None) -> None:
    """Write weights, config and JSON-able ``meta`` as a plain dict (``weights_only`` loadable)."""
    torch.save(network_blob(model, meta), Path(path))


def network_from_blob(blob, classes: dict[str, type[FieldNetwork]] | None = None) -> FieldNetwork:
    """Rebuild a network from :func:`save_network`'s dict; ValueError if it is not one.

    ``classes``: subclasses by name (their constructor takes ``(encoding, activation, hidden, seed)``
    like :class:`FieldNetwork`'s); the saved class name picks one, else a plain FieldNetwork.
    """
    if not isinstance(blob, dict) or blob.get("format") != FILE_FORMAT:
        raise ValueError(f"not a field network saved by field.network.save_network (format {FILE_FORMAT})")
    cfg = dict(blob["config"])
    enc_cfg = dict(cfg.pop("encoding"))
    encoding = encoding_from_config(enc_cfg.pop("kind"), enc_cfg)
    cls = (classes or {}).get(blob.get("class"), FieldNetwork)
    model = cls(encoding, **cfg)
    model.load_state_dict(blob["state_dict"])
    return model


def load_network(path: str | Path, classes: dict[str, type[FieldNetwork]] | None = None):
    """``(network, meta)`` from a file written by :func:`save_network`."""
    blob = torch.load(Path(path), map_location="cpu", weights_only=True)
    try:
        return network_from_blob(blob, classes), dict(blob.get("meta", {}))
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
