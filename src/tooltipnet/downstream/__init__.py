"""From 2D tips to what users do with them.

* :mod:`~tooltipnet.downstream.tracking`: tips over a video or a folder of masks, jaw identity kept, Kalman/RTS
  smoothing, NaN gaps (``tooltipnet track``).
* :mod:`~tooltipnet.downstream.calibration` and :mod:`~tooltipnet.downstream.stereo`: stereo calibrations
  (SurgPose INI, OpenCV files) and triangulation to millimetres in the left camera frame
  (``tooltipnet triangulate``).
* :mod:`~tooltipnet.downstream.registration`: rigid/similarity transform from touch-point pairs, FRE,
  leave-one-out TRE, outliers (``tooltipnet register``).

Submodules are imported on demand (OpenCV and filterpy load only where they are used).
"""
