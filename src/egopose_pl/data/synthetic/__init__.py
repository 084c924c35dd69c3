"""Synthetic egocentric data: procedural and imported motion (body, motion_io), the head-mounted
fisheye rig (rig) and a CPU renderer (render). The recipe is egopose_pl.recipes.synthetic."""
