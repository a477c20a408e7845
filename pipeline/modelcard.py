"""Reading a model card (``card.json``) and checking it against its weights.

A card is an input like any other (someone may hand you a model folder): it
is read through :mod:`pipeline.inputs`, and every field recall relies on is
checked, so a damaged card is one clear error (exit 6), never a traceback.
"""

from __future__ import annotations

from pathlib import Path

from .errors import ArtifactError
from .inputs import load_json, short


def _int(card, key, path, lo=1, hi=1 << 16) -> int:
    v = card.get(key)
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise ArtifactError(f"{path}: key '{key}': expected an integer in {lo}..{hi}, got {short(v)}")
    return v


def read_card(path: Path) -> dict:
    """The card's fields recall needs, checked: depth, dimension, architecture, normalisation."""
    def err(problem):
        return ArtifactError(f"{path}: {problem}; retrain (`pipeline run train`) or restore the "
                             f"model folder")

    card = load_json(path, err)
    if not isinstance(card, dict):
        raise err(f"expected a JSON object, got {short(card)}")
    _int(card, "depth", path, 1, 16)
    dim = _int(card, "dimension", path, 2, 1 << 16)
    arch = card.get("architecture")
    if not isinstance(arch, dict):
        raise err(f"key 'architecture': expected an object, got {short(arch)}")
    _int(arch, "hidden_layers", f"{path}: architecture", 1, 64)
    _int(arch, "hidden_units", f"{path}: architecture", 1, 1 << 16)
    norm = card.get("normalisation")
    if not isinstance(norm, dict):
        raise err(f"key 'normalisation': expected an object with low and high, got {short(norm)}")
    for k in ("low", "high"):
        v = norm.get(k)
        if not (isinstance(v, list) and len(v) == dim and all(
                isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
            raise err(f"key 'normalisation.{k}': expected {dim} numbers (the dimension), got {short(v)}")
    if not all(lo < hi for lo, hi in zip(norm["low"], norm["high"])):
        raise err("key 'normalisation': every low must be below its high")
    experts = card.get("experts", 1)
    if isinstance(experts, bool) or not isinstance(experts, int) or not 1 <= experts <= 1024:
        raise err(f"key 'experts': expected an integer in 1..1024, got {short(experts)}")
    nodes = card.get("expert_nodes", 0)
    if isinstance(nodes, bool) or not isinstance(nodes, int) or not 0 <= nodes <= 2 ** card["depth"] - 1:
        raise err(f"key 'expert_nodes': expected an integer in 0..{2 ** card['depth'] - 1}, got "
                  f"{short(nodes)}")
    if card.get("environment") is not None and not isinstance(card["environment"], dict):
        raise err(f"key 'environment': expected an object, got {short(card['environment'])}")
    return card


def check_weights(card: dict, layers: list, weights_path: Path) -> None:
    """The tensors must have the shapes the card's depth, dimension and architecture imply."""
    m, experts, m_e = 2 ** card["depth"] - 1, card.get("experts", 1), card.get("expert_nodes", 0)
    k = m if experts == 1 else experts * m_e + (m - m_e)  # nets.network_layout
    dim = card["dimension"]
    units = card["architecture"]["hidden_units"]
    n = len(layers)
    for i, (w, b) in enumerate(layers):
        want_in = 2 * dim if i == 0 else units
        want_out = dim if i == n - 1 else units
        if tuple(w.shape) != (k, want_in, want_out) or tuple(b.shape) != (k, want_out):
            raise ArtifactError(
                f"{weights_path}: layer {i} has shapes {tuple(w.shape)} and {tuple(b.shape)}, but the "
                f"card (depth {card['depth']}, dimension {dim}, {units} hidden units) implies "
                f"{(k, want_in, want_out)} and {(k, want_out)}; the card and the weights disagree: "
                f"retrain or restore both")
