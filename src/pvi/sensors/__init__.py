"""Camera crops and lidar bird's-eye views of prediction targets (stage ``render``).

* ``geometry``: quaternions and the calibration chain world -> ego (vehicle) -> sensor -> image;
* ``camera``: JPEG decoding, pixel projection of a target centre, zero-padded crops;
* ``lidar``: ``.pcd.bin`` / ``.pcd`` loading, sweep -> world, ground removal, BEV rasterisation;
* ``render``: the stage (every target of every window, one image / sweep load per frame);
* ``sheet``: the contact sheet ``reports/figures/sensor_samples.png``.

Conventions (the normalised tables, ``pvi.data.schema``): quaternions are w, x, y, z; a pose
``(t, q)`` maps its own frame into the parent frame, ``p_parent = R(q) p + t`` (calibration:
sensor -> vehicle, ego pose: vehicle -> world).  Camera frame = nuScenes optical frame (x right,
y down, z forward); pixels ``(K p)[:2] / p_z`` without distortion (nuScenes images are undistorted,
the simulator renders a pinhole camera).
"""
