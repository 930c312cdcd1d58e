# The built-in da Vinci Large Needle Driver, written by tooltipnet.sim.instrument.write_lnd_assets.
name: large_needle_driver
urdf: lnd.urdf
joints:
  roll: roll
  pitch: pitch
  yaw: {jaw1: 1.0, jaw2: 1.0}
  opening: {jaw1: 0.5, jaw2: -0.5}
limits:
  roll: [-4.538, 4.538]
  pitch: [-1.396, 1.396]
  yaw: [-1.396, 1.396]
  opening: [0.0, 1.396]
parts: {shaft: shaft, wrist: wrist, jaw1: gripper, jaw2: gripper}
jaws: {jaw1: 1, jaw2: 2}
tips:
  - {link: jaw1, point: [0.0, 0.0, 0.0102]}
  - {link: jaw2, point: [0.0, 0.0, 0.0102]}
shaft_axis: [0.0, 0.0, 1.0]
