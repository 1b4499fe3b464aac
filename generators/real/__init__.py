"""Real RGB-D data: import frames and masks, fill depth holes, fit table planes and 3D boxes.

Modules (import them directly; only ``plane`` and ``boxfit`` need open3d):

- ``frames``: ``RealConfig``, ``import_frames(root, cfg)`` and the folder layouts.
- ``masks``: mask formats (label image, PNG folder, SAM JSON with COCO RLE, ``.npz``) and SAM.
- ``readers``: RGB, depth, intrinsics and pose files.
- ``inpaint``: ``inpaint_depth`` (colorization as in the NYU toolbox, OpenCV, nearest).
- ``plane``: back-projection, RANSAC table plane, table frame.
- ``boxfit``: ``fit_boxes(sample, cfg)`` and ``annotate_sample``.
- ``metrics``: oriented-box IoU and the error measures used by tests and benchmarks.
- ``synthetic``: rendered box scenes degraded like a real sensor and SAM (tests, benchmarks).
"""
