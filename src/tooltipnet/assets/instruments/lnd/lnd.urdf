<?xml version="1.0"?>
<robot name="large_needle_driver">
  <link name="base">
  </link>
  <link name="shaft">
    <visual><geometry><mesh filename="shaft.obj"/></geometry></visual>
  </link>
  <link name="wrist">
    <visual><geometry><mesh filename="wrist.obj"/></geometry></visual>
  </link>
  <link name="jaw1">
    <visual><geometry><mesh filename="jaw1.obj"/></geometry></visual>
  </link>
  <link name="jaw2">
    <visual><geometry><mesh filename="jaw2.obj"/></geometry></visual>
  </link>
  <joint name="roll" type="revolute">
    <parent link="base"/><child link="shaft"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-4.538" upper="4.538" effort="1" velocity="1"/>
  </joint>
  <joint name="pitch" type="revolute">
    <parent link="shaft"/><child link="wrist"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1.396" upper="1.396" effort="1" velocity="1"/>
  </joint>
  <joint name="jaw1" type="revolute">
    <parent link="wrist"/><child link="jaw1"/>
    <origin xyz="0 0 0.0091" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-3.14159" upper="3.14159" effort="1" velocity="1"/>
  </joint>
  <joint name="jaw2" type="revolute">
    <parent link="wrist"/><child link="jaw2"/>
    <origin xyz="0 0 0.0091" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-3.14159" upper="3.14159" effort="1" velocity="1"/>
  </joint>
</robot>
