<mujoco model="spreader_full_nopool_tau70">
  <compiler angle="radian"/>

  <option timestep="5e-05" integrator="implicitfast" cone="elliptic" iterations="50">
    <flag sleep="enable" speculative="enable"/>
  </option>

  <size nkey="1"/>

  <statistic extent="3" center="0 1 -0.3"/>

  <visual>
    <global offwidth="1280" offheight="960"/>
    <quality shadowsize="0" offsamples="0" numslices="8" numstacks="6"/>
  </visual>

  <worldbody>
    <geom name="ground" size="0 0 1" pos="0 0 -1" type="plane" contype="2" conaffinity="0" priority="1" friction="0.66" solref="0 -28000" solimp="0.995 0.995" rgba="0.45 0.38 0.3 1"/>
    <site name="disc_px_inlet" size="0.03" pos="0.129218 -0.0796956 0.00102969" rgba="0.2 0.9 0.2 0.3"/>
    <site name="disc_nx_inlet" size="0.03" pos="-0.129218 -0.0796956 0.00102969" rgba="0.2 0.9 0.2 0.3"/>
    <light name="sun" castshadow="false" pos="0 3 4" dir="0 -0.6 -0.8" type="directional"/>
    <body name="disc_px" pos="0.16 0 0" quat="0 0.130526 0 0.991445">
      <joint name="disc_px_spin" axis="1 0 0"/>
      <geom name="disc_px_plate" size="0.25 0.0025" pos="-0.0025 0 0" quat="0.707107 0 0.707107 0" type="cylinder" contype="0" conaffinity="0" rgba="0.55 0.57 0.6 1" density="7900"/>
      <geom name="disc_px_blade0" size="0.105 0.03 0.002" pos="0.0281908 0.0102606 0.145" quat="0.579228 -0.40558 -0.579228 -0.40558" type="box" contype="0" conaffinity="0" rgba="0.85 0.35 0.15 1" density="7900"/>
      <geom name="disc_px_blade1" size="0.105 0.03 0.002" pos="0.0281908 0.145 -0.0102606" quat="-0.122788 0.696364 0.696364 -0.122788" type="box" contype="0" conaffinity="0" rgba="0.85 0.35 0.15 1" density="7900"/>
      <geom name="disc_px_blade2" size="0.105 0.03 0.002" pos="0.0281908 -0.0102606 -0.145" quat="0.40558 0.579228 0.40558 -0.579228" type="box" contype="0" conaffinity="0" rgba="0.85 0.35 0.15 1" density="7900"/>
      <geom name="disc_px_blade3" size="0.105 0.03 0.002" pos="0.0281908 -0.145 0.0102606" quat="0.696364 0.122788 -0.122788 -0.696364" type="box" contype="0" conaffinity="0" rgba="0.85 0.35 0.15 1" density="7900"/>
    </body>
    <body name="disc_nx" pos="-0.16 0 0" quat="0.991445 0 -0.130526 0">
      <joint name="disc_nx_spin" axis="1 0 0"/>
      <geom name="disc_nx_plate" size="0.25 0.0025" pos="-0.0025 0 0" quat="0.707107 0 0.707107 0" type="cylinder" contype="0" conaffinity="0" rgba="0.55 0.57 0.6 1" density="7900"/>
      <geom name="disc_nx_blade0" size="0.105 0.03 0.002" pos="0.0281908 -0.0102606 0.145" quat="-0.40558 0.579228 0.40558 0.579228" type="box" contype="0" conaffinity="0" rgba="0.85 0.35 0.15 1" density="7900"/>
      <geom name="disc_nx_blade1" size="0.105 0.03 0.002" pos="0.0281908 -0.145 -0.0102606" quat="0.696364 -0.122788 0.122788 -0.696364" type="box" contype="0" conaffinity="0" rgba="0.85 0.35 0.15 1" density="7900"/>
      <geom name="disc_nx_blade2" size="0.105 0.03 0.002" pos="0.0281908 0.0102606 -0.145" quat="0.579228 0.40558 0.579228 -0.40558" type="box" contype="0" conaffinity="0" rgba="0.85 0.35 0.15 1" density="7900"/>
      <geom name="disc_nx_blade3" size="0.105 0.03 0.002" pos="0.0281908 0.145 0.0102606" quat="0.122788 0.696364 0.696364 0.122788" type="box" contype="0" conaffinity="0" rgba="0.85 0.35 0.15 1" density="7900"/>
    </body>
    <body name="hopper" pos="0 0 0.35">
      <geom name="hopper_wall_px" size="0.005 0.135 0.2" pos="0.155 0 0.2" type="box" contype="2" conaffinity="0" priority="1" friction="0.11" solref="0 -32000" solimp="0.995 0.995" rgba="0.55 0.57 0.6 1"/>
      <geom name="hopper_wall_nx" size="0.005 0.135 0.2" pos="-0.155 0 0.2" type="box" contype="2" conaffinity="0" priority="1" friction="0.11" solref="0 -32000" solimp="0.995 0.995" rgba="0.55 0.57 0.6 1"/>
      <geom name="hopper_wall_py" size="0.15 0.005 0.2" pos="0 0.13 0.2" type="box" contype="2" conaffinity="0" priority="1" friction="0.11" solref="0 -32000" solimp="0.995 0.995" rgba="0.55 0.57 0.6 1"/>
      <geom name="hopper_wall_ny" size="0.15 0.005 0.2" pos="0 -0.13 0.2" type="box" contype="2" conaffinity="0" priority="1" friction="0.11" solref="0 -32000" solimp="0.995 0.995" rgba="0.55 0.57 0.6 1"/>
      <geom name="hopper_floor_mid" size="0.03 0.125 0.005" pos="0 0 -0.005" type="box" contype="2" conaffinity="0" priority="1" friction="0.11" solref="0 -32000" solimp="0.995 0.995" rgba="0.55 0.57 0.6 1"/>
      <body name="baffle" pos="0 0 -0.015">
        <joint name="baffle_slide" type="slide" range="0 0.27" axis="0 1 0"/>
        <geom name="baffle_plate" size="0.155 0.125 0.005" type="box" contype="2" conaffinity="0" priority="1" friction="0.11" solref="0 -32000" solimp="0.995 0.995" rgba="0.55 0.57 0.6 1" density="7900"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <general name="disc_px_motor" joint="disc_px_spin" input="vel" biastype="affine" gainprm="200" biasprm="0 0 -200"/>
    <general name="disc_nx_motor" joint="disc_nx_spin" input="vel" biastype="affine" gainprm="200" biasprm="0 0 -200"/>
    <general name="baffle_motor" joint="baffle_slide" input="pos" biastype="affine" gainprm="2000" biasprm="0 -2000 -200"/>
  </actuator>

  <sensor>
    <contact subtree1="world" data="dist" reduce="mindist" name="deepest_contact"/>
  </sensor>

  <keyframe>
    <key name="spinning" qvel="73.3038 -73.3038 0" ctrl="73.3038 -73.3038 0"/>
  </keyframe>
</mujoco>
