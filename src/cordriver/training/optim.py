"""AdamW parameter groups: weight decay on the weight matrices of linear layers only.

Weight decay pulls a parameter towards 0. That regularises the weight matrices of linear,
convolution, attention and recurrent layers, but on the other parameters it does harm: a
LayerNorm / BatchNorm gain pulled towards 0 shrinks the normalised signal, a bias has no
scale to regularise, and an embedding row (a category, a token type, a learned query)
is pulled towards 0 at every step whether or not its category occurs in the batch.

The rule is PlanTF's (``jchengai/planTF``, ``src/models/planTF/lightning_trainer.py``,
``LightningTrainer.configure_optimizers``): decayed are the parameters whose name contains
``weight`` (and not ``bias``) of a :data:`DECAYED_MODULES` module; not decayed are biases,
the weights of every other module (norms, ``nn.Embedding``) and free parameters named
neither weight nor bias (learned embeddings such as ``AgentEncoder.step_embedding``, the QP's
``log_q`` / ``log_r``). PlanTF asserts that every weight belongs to a listed module type;
here the weight of an unlisted module type is not decayed (the safe side). nanoGPT
(``karpathy/nanoGPT``, ``model.py``, ``GPT.configure_optimizers``) uses ``p.dim() >= 2``
instead, which also decays ``nn.Embedding`` tables; that is not done here.
"""

from __future__ import annotations

from collections.abc import Iterator

from torch import nn

DECAYED_MODULES: tuple[type[nn.Module], ...] = (
    nn.Linear,
    nn.Conv1d,
    nn.Conv2d,
    nn.Conv3d,
    nn.MultiheadAttention,
    nn.RNNBase,  # LSTM, GRU, RNN
)
"""Module types whose weights are decayed (PlanTF's whitelist)."""


def _owned_parameters(module: nn.Module) -> Iterator[tuple[str, str, nn.Module, nn.Parameter]]:
    """``(full name, local name, owning module, parameter)`` once per parameter (shared ones once)."""
    seen: set[int] = set()
    for module_name, owner in module.named_modules():
        for local, param in owner.named_parameters(recurse=False):
            if id(param) in seen:
                continue
            seen.add(id(param))
            yield (f"{module_name}.{local}" if module_name else local), local, owner, param


def is_decayed(local_name: str, owner: nn.Module) -> bool:
    """True for a weight (not a bias) of a :data:`DECAYED_MODULES` layer."""
    return isinstance(owner, DECAYED_MODULES) and "weight" in local_name and "bias" not in local_name


def split_decay(module: nn.Module, *, trainable_only: bool = False) -> tuple[list[str], list[str]]:
    """Full parameter names of ``module`` that are decayed and that are not, in module order.

    Every parameter is in exactly one of the two lists (a shared parameter once, under the
    first name ``named_modules`` gives it). ``trainable_only`` leaves out frozen parameters.
    """
    decay, no_decay = [], []
    for name, local, owner, param in _owned_parameters(module):
        if trainable_only and not param.requires_grad:
            continue
        (decay if is_decayed(local, owner) else no_decay).append(name)
    return decay, no_decay


def parameter_groups(
    module: nn.Module, weight_decay: float, *, trainable_only: bool = False, **options: float
) -> list[dict]:
    """Two AdamW parameter groups of ``module``: decayed with ``weight_decay`` and not (0).

    Args:
        module: the model (every parameter goes to exactly one group).
        weight_decay: the decay of the weight matrices.
        trainable_only: leave out parameters with ``requires_grad=False``.
        **options: per-group optimizer options added to both groups (e.g. ``lr``).

    Returns:
        ``[{"params", "weight_decay", **options}, ...]``, decayed first, empty groups left out.
    """
    params = {name: param for name, _, _, param in _owned_parameters(module)}
    decay, no_decay = split_decay(module, trainable_only=trainable_only)
    groups = []
    for names, wd in ((decay, weight_decay), (no_decay, 0.0)):
        if names:
            groups.append({"params": [params[n] for n in names], "weight_decay": wd, **options})
    return groups
