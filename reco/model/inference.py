"""Inference-time rewrites of a trained model that change its speed, not its function.

:func:`fold_batchnorm` folds every BatchNorm that directly follows a convolution into that convolution's
weights and bias (exact up to float rounding in eval mode); the normalisation then costs nothing. A folded
model can no longer be trained or saved as a checkpoint of the original layout.
"""

from __future__ import annotations

from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

__all__ = ["fold_batchnorm"]

# Attribute pairs (convolution, its BatchNorm) inside residual blocks and the ResNet stem.
_NAMED_PAIRS = (("conv1", "bn1"), ("conv2", "bn2"), ("conv3", "bn3"))


def fold_batchnorm(module: nn.Module) -> nn.Module:
    """Fold, in place, each ``Conv2d`` -> ``BatchNorm2d`` pair (consecutive in an ``nn.Sequential``, or
    ``convN`` / ``bnN`` attributes of one module) into the convolution; the BatchNorm becomes ``Identity``.

    Returns ``module``. Raises ValueError when it is in training mode (running statistics must be frozen).
    """
    if module.training:
        raise ValueError("fold_batchnorm needs a module in eval mode (call .eval() first)")
    for parent in module.modules():
        if isinstance(parent, nn.Sequential):
            children = list(parent._modules.items())
            for (conv_name, conv), (bn_name, bn) in zip(children, children[1:]):
                if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                    parent._modules[conv_name] = fuse_conv_bn_eval(conv, bn)
                    parent._modules[bn_name] = nn.Identity()
        for conv_name, bn_name in _NAMED_PAIRS:
            conv, bn = getattr(parent, conv_name, None), getattr(parent, bn_name, None)
            if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                setattr(parent, conv_name, fuse_conv_bn_eval(conv, bn))
                setattr(parent, bn_name, nn.Identity())
    return module
