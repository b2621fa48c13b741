"""Motion planning for the action object: meshes from clouds, FCL collision checks, OMPL paths.

Frames and conventions (as in :mod:`taxpose_cli.se3`): point clouds are row arrays (K, 3) in
the frame of the input files (metres); a pose is a 4×4 homogeneous transform acting on column
vectors, ``p' = R p + t`` (on a row array ``P @ R.T + t``), that moves the action cloud *as
observed* (identity = the observed pose) to somewhere else in that same frame.

Heavy libraries (scikit-image, trimesh, python-fcl, OMPL) are imported inside functions.
"""
