"""Rosbag extraction to ``jaxcomp-sequence/1`` and writing sequences back out as bags.

Extraction (:func:`extract_bag`) reads ROS 1 ``.bag`` files and ROS 2 bag directories (sqlite3 or
mcap storage) through ``rosbags.highlevel.AnyReader`` in two streaming passes, so a 50 GB bag
never has to fit in memory. Writing (:func:`write_bag`) turns a sequence into a bag with the
TerraSentia preset's topics.

* :mod:`~jaxcomp.data.bag.config`: topic names, robot presets (the TerraSentia camera mount) and
  ``ExtractConfig`` (the options' domains, and the checks of K, the mount and the depth range);
* :mod:`~jaxcomp.data.bag.reader`: ``Bag``, an open bag, its reader errors turned into one-line
  ``BagError`` messages, and ``check_bag_input`` (is it a bag at all);
* :mod:`~jaxcomp.data.bag.scan`: ``pass1``, the stamps, poses, commands and calibration of a bag
  (and its two clocks);
* :mod:`~jaxcomp.data.bag.calib`: ``resolve_K`` and ``resolve_T_base_camera``, K and the camera
  mount, and their precedence;
* :mod:`~jaxcomp.data.bag.sync`: ``sync``, which images become frames, with which pose, depth
  and command;
* :mod:`~jaxcomp.data.bag.extract`: ``extract_bag``, ``extract_bags`` (several, in
  parallel), and the steps the replay's bag source shares: ``select_topics`` (topic
  selection), ``plan_bag`` (calibration and sync after pass 1) and ``pair_frames`` (pass 2);
* :mod:`~jaxcomp.data.bag.write`: ``write_bag`` (and ``check_bag_output``).

ROS message decoding and encoding live in :mod:`jaxcomp.data.rosbag_msgs`.
"""

from jaxcomp.data.bag.config import (
    PRESETS,
    TERRASENTIA_NODE_MATRIX,
    ExtractConfig,
    Preset,
    Topics,
    check_depth_range,
    intrinsics_matrix,
    rigid_matrix,
    terrasentia_T_base_camera,
)
from jaxcomp.data.bag.extract import bag_stem, check_extract_paths, extract_bag, extract_bags
from jaxcomp.data.bag.reader import check_bag_input
from jaxcomp.data.bag.write import BAG_FRAMES, check_bag_output, write_bag

__all__ = [
    "Topics",
    "Preset",
    "PRESETS",
    "TERRASENTIA_NODE_MATRIX",
    "terrasentia_T_base_camera",
    "ExtractConfig",
    "intrinsics_matrix",
    "rigid_matrix",
    "check_depth_range",
    "extract_bag",
    "extract_bags",
    "check_extract_paths",
    "check_bag_input",
    "bag_stem",
    "write_bag",
    "check_bag_output",
    "BAG_FRAMES",
]
