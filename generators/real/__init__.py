"""Real RGB-D data: import frames and masks, fill depth holes, fit table planes and 3D boxes.

Modules (import them directly; only ``plane``, ``fitframe`` and ``boxfit`` need open3d):

- ``frames``: ``import_frames(root, cfg)`` / ``import_shard``: frames -> ``Sample``s, with
  ``ImportStats`` (skipped frames, mask ids out of range).
- ``layouts``: the folder layouts (``LAYOUTS``) and the import options (``FrameConfig``).
- ``fitconfig``: the annotate-side options (``FitConfig``: inpainting, plane, box fit).
- ``config``: ``RealConfig`` = ``FrameConfig`` + ``FitConfig``, the ``[generate.real]`` /
  ``[annotate.real]`` table.
- ``categories``: the optional per-frame categories file.
- ``masks``: mask formats (label image, PNG folder, SAM JSON with COCO RLE, ``.npz``) and SAM.
- ``readers``: RGB, depth, intrinsics and pose files (JSON, YAML, restricted pickle).
- ``safe_pickle``: the restricted unpickler (plain data and numpy arrays only).
- ``inpaint``: ``inpaint_depth`` (colorization as in the NYU toolbox, OpenCV, nearest).
- ``plane``: back-projection, RANSAC table plane, table frame.
- ``boxfit``: ``fit_boxes(sample, cfg)`` and ``annotate_sample``.
- ``faces``: an object's visible faces and its top (``find_faces``, ``joint_axes``).
- ``fitframe``: the per-frame arrays of a fit and the point sets of a mask crop.
- ``boxes``: the top face's rectangle, the box under it, its confidence and flags.
- ``support``: what holds an object up (table, another object, the gripper).
- ``fitcheck``: grade a fitted box against its own mask's depth points.
- ``sensor``: a real RGB-D sensor's depth errors (``SensorModel``, ``degrade_depth``).
- ``solids``: splatted depth frames of boxes and bowls at any pose (tests, benchmarks).
- ``metrics``: oriented-box IoU and the error measures used by tests and benchmarks.
"""
