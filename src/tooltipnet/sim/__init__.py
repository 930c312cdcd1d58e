"""The instrument simulator: a posed Large Needle Driver (or a URDF instrument) in front of a pinhole camera,
rendered into exact part-label, jaw-id and instance-id maps with the true jaw tips.

Modules, in the order data flows: ``kinematics`` (joint chain, LND closed form) -> ``instrument`` (meshes tagged
with parts; procedural LND; URDF + YAML loader) -> ``camera`` -> ``render`` (moderngl EGL) -> ``scene`` (pose
sampler) -> ``dataset`` (the dataset on disk). The API is summarised in ``docs/architecture.md``.
"""
