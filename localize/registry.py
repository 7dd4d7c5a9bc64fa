"""Names the stages, their files and the command line share: backbones, taps, descriptors, modes.

This module needs no PyTorch, so the ``dus`` command line can offer these as choices
without importing it. Each name is defined here once; the modules that implement
them (:mod:`localize.backbones`, :mod:`localize.features`, :mod:`localize.featurestore`)
read them from here.
"""

from __future__ import annotations

#: Backbones :func:`localize.backbones.load_backbone` builds.
BACKBONES = ("vgg16", "efficientnet-lite0")
#: The paper's backbone, the default everywhere but the demo.
DEFAULT_BACKBONE = "vgg16"
#: The fast backbone the demo uses by default (about 6x VGG16's patches per second).
FAST_BACKBONE = "efficientnet-lite0"
#: Named weight sets (besides a PATH to a torchvision-layout state dict).
WEIGHTS = ("auto", "packaged", "torchvision")

#: VGG16 taps: the index into ``features`` whose output is returned. The paper's
#: "layer 14" is block4_pool (14x14x512 at 224 px) and "layer 18" is block5_pool (7x7x512).
VGG16_TAPS = {
    "block1_pool": 4, "block2_conv2": 8, "block2_pool": 9, "block3_conv3": 15, "block3_pool": 16,
    "block4_conv3": 22, "block4_pool": 23, "block5_conv3": 29, "block5_pool": 30,
    "layer14": 23, "layer18": 30,
}
#: EfficientNet-Lite0's one tap: its last feature map.
LITE0_TAPS = {"head": -1}
#: Every tap name any backbone knows.
TAPS = tuple(dict.fromkeys([*VGG16_TAPS, *LITE0_TAPS]))
#: Output stride (input pixels per feature cell) of the taps a feature store can use.
TAP_STRIDE = {"block2_conv2": 2, "block3_conv3": 4, "block3_pool": 8, "block4_conv3": 8, "block4_pool": 16, "layer14": 16,
              "block5_conv3": 16, "block5_pool": 32, "layer18": 32, "head": 32}
STORE_LAYERS = tuple(t for t in TAP_STRIDE if TAP_STRIDE[t] >= 4)

#: Window descriptors of a feature store (see :mod:`localize.descriptors`).
DESCRIPTORS = ("compact", "flat")
#: How a store computes window features: one pass over the map, or one per window (the paper's).
STORE_MODES = ("dense", "patch")
#: FAISS indexes a store may carry.
FAISS_KINDS = ("flat", "ivf", "ivfpq")
#: How the evaluation turns its query windows: north-up, at random headings given exactly,
#: given within a tolerance, or not given at all.
ROTATE_MODES = ("none", "known", "tolerance", "unknown")
