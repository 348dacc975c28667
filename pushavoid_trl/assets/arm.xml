<!-- The 4-DOF RPPR harvesting arm (base yaw R, lift P, reach P, wrist roll R).
     One file for MuJoCo (composer Arm entity) and pytorch-kinematics (pushavoid_trl/kinematics.py):
     every joint has a range, joint pos is 0 0 0, one joint per body (pytorch-kinematics' MJCF rules).
     The base sits at the world origin; the boom points along +x at yaw 0.
     Damping: revolute 0.8, prismatic 50 (paper Table 2). -->
<mujoco model="arm">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <joint armature="0.01"/>
    <geom contype="1" conaffinity="0" rgba="0.55 0.57 0.6 1" density="500"/>
    <default class="revolute">
      <joint type="hinge" damping="0.8"/>
    </default>
    <default class="prismatic">
      <joint type="slide" damping="50"/>
    </default>
  </default>
  <worldbody>
    <body name="base" pos="0 0 0">
      <geom name="base_plate" type="cylinder" size="0.16 0.03" pos="0 0 0.03" rgba="0.25 0.25 0.28 1"/>
      <body name="yaw_link" pos="0 0 0.06">
        <joint name="yaw" class="revolute" axis="0 0 1" range="-1.3 1.3"/>
        <geom name="column" type="box" size="0.05 0.05 1.05" pos="-0.12 0 1.05" rgba="0.3 0.3 0.33 1"/>
        <body name="lift_link" pos="0 0 0" gravcomp="1">
          <joint name="lift" class="prismatic" axis="0 0 1" range="0.45 1.95"/>
          <geom name="carriage" type="box" size="0.07 0.07 0.06" pos="-0.12 0 0" mass="2.0"/>
          <body name="reach_link" pos="0 0 0" gravcomp="1">
            <joint name="reach" class="prismatic" axis="1 0 0" range="0.0 0.75"/>
            <geom name="forearm" type="capsule" fromto="-0.35 0 0 0.17 0 0" size="0.03" mass="1.0"/>
            <body name="wrist_link" pos="0.2 0 0" gravcomp="1">
              <joint name="wrist" class="revolute" axis="1 0 0" range="-1.57 1.57"/>
              <geom name="wrist_housing" type="cylinder" fromto="-0.03 0 0 0.0 0 0" size="0.04" mass="0.3"/>
              <!-- the gripper entity attaches here; the tool-centre point sits between the fingers -->
              <site name="gripper_mount" pos="0 0 0" size="0.005"/>
              <site name="tcp" pos="0.09 0 0" size="0.006" rgba="1 0 0 1" group="4"/>
              <!-- eye-in-hand camera on a bracket above the palm, high enough that the top finger stays out of its
                   view; the hand-eye transform is this site's pose in wrist_link -->
              <site name="camera_mount" pos="-0.02 0 0.13" size="0.005" group="4"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position name="yaw" joint="yaw" kp="8000" kv="140" ctrlrange="-1.3 1.3"/>
    <position name="lift" joint="lift" kp="40000" kv="600" ctrlrange="0.45 1.95"/>
    <position name="reach" joint="reach" kp="20000" kv="300" ctrlrange="0.0 0.75"/>
    <position name="wrist" joint="wrist" kp="60" kv="4" ctrlrange="-1.57 1.57"/>
  </actuator>
</mujoco>
