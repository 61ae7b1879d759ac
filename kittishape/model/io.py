"""Weights files: safetensors tensors + the model config (and training facts) as metadata."""

from __future__ import annotations

import json
from pathlib import Path

from kittishape.errors import UserError
from kittishape.model.config import ModelConfig
from kittishape.model.network import TemporalCompletionNet

FORMAT = "kittishape-temporal-v1"


def save_weights(net: TemporalCompletionNet, path: Path, info: dict | None = None) -> None:
    """Write ``net`` to a safetensors file (atomically) with its config in the metadata."""
    from safetensors.torch import save

    from kittishape.formats.atomic import atomic_write_bytes

    meta = {"format": FORMAT, "config": json.dumps(net.cfg.to_dict()),
            "info": json.dumps(info or {})}
    tensors = {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    atomic_write_bytes(Path(path), save(tensors, metadata=meta))


def load_weights(path: Path, device: str = "cpu") -> tuple[TemporalCompletionNet, dict]:
    """Load a network written by :func:`save_weights`; a missing or mismatched file is a
    :class:`UserError`."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise UserError(f"weights file not found: {path} (train one with kittishape train, or "
                        "pass --method accumulate)")
    try:
        with safe_open(str(path), framework="pt", device=device) as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as e:  # safetensors raises its own error types for corrupt headers
        raise UserError(f"{path}: not a readable safetensors file ({e})") from None
    if meta.get("format") != FORMAT:
        raise UserError(f"{path}: not a kittishape temporal-network weights file "
                        f"(format {meta.get('format')!r}, expected {FORMAT!r})")
    cfg = ModelConfig.from_dict(json.loads(meta["config"]))
    net = TemporalCompletionNet(cfg)
    missing, unexpected = net.load_state_dict(tensors, strict=False)
    if missing or unexpected:
        raise UserError(f"{path}: weights do not match the network "
                        f"({len(missing)} missing, {len(unexpected)} unexpected tensors)")
    return net.to(device).eval(), json.loads(meta.get("info", "{}"))
