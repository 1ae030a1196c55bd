"""Raw robot logs -> the NWM / NoMaD processed format (``rae_nwm_jax.data.nwm_format``).

Behaves as NoMaD's public data scripts (visualnav-transformer ``train/process_recon.py``,
``process_bags.py`` with ``process_bags_config.yaml``, ``process_data_utils.py``, ``data_split.py``):

- :mod:`.recon`: RECON HDF5 files, one trajectory per file, frames as recorded.
- :mod:`.rosbag`: ROS1 bags and ROS2 bags / MCAP (the pure-Python ``rosbags`` library), sampled at
  4 Hz, per-dataset topics, image processing and yaw offset, cut where the robot stops or backs up.
- :mod:`.split`: seeded ``data_splits/<dataset>/{train,test}/traj_names.txt`` keeping each recording
  (the pieces of one bag or file) in one split.
- :mod:`.common`: cutting, resumable writing (temp folder, then rename) and the summary of what was
  written and what was skipped and why.

Where these differ from NoMaD's scripts (each keeps a trajectory usable instead of bridging or
crashing): a corrupt image, an odometry / image gap, or a non-finite pose ends the trajectory and is
counted; a piece keeps the last frame of its forward run (NoMaD's ``filter_backwards`` drops it);
pieces shorter than ``min_length`` are dropped and counted; hidden files met in a folder (macOS ``._x``
copies) are not read and are listed; ``split`` does not scatter one recording's pieces over train and
test. Piece names and numbering are NoMaD's.
"""
