<!-- A holonomic base for the paper's double integrator under physics (robot only; scene.xml adds floor and
     light). Planar joints slide x, slide y, hinge yaw carry the whole base; force actuators push it in the
     world frame and a yaw servo holds its heading. Parameters: README.md. Frame "base": origin on the floor
     on the chassis axis (the control point), x forward, z up. -->
<mujoco model="omni">
  <compiler angle="radian" autolimits="true"/>

  <option integrator="implicitfast" timestep="0.002"/>

  <default>
    <default class="omni">
      <!-- Geom groups as for diffdrive: 2 = chassis (lidar-visible), 3 = wheels, 4 = decoration. -->
      <geom group="2" rgba="0.70 0.45 0.26 1"/>
      <site group="5" rgba="1 0.3 0.1 1" size="0.02"/>
      <default class="chassis">
        <geom type="cylinder" size="0.3 0.15" mass="14"/>
      </default>
      <default class="planar">
        <!-- Rolling resistance of the omni wheels, modelled as viscous damping [N s/m]. -->
        <joint type="slide" damping="0.5"/>
      </default>
      <default class="roller">
        <!-- Omni wheels carry no load here (the planar joints do), so they make no contact. -->
        <geom type="cylinder" size="0.06 0.02" mass="0.5" group="3" contype="0" conaffinity="0"
              rgba="0.1 0.1 0.1 1"/>
      </default>
      <default class="decor">
        <geom contype="0" conaffinity="0" group="4" mass="0" rgba="0.15 0.15 0.15 1"/>
      </default>
      <default class="push">
        <!-- Planar force limit [N]: 5 m/s^2 on the 15.5 kg base. -->
        <motor ctrlrange="-77.5 77.5"/>
      </default>
      <default class="yaw_servo">
        <position kp="60" kv="12" forcerange="-15 15"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="base" childclass="omni">
      <joint name="x" class="planar" axis="1 0 0"/>
      <joint name="y" class="planar" axis="0 1 0"/>
      <joint name="yaw" type="hinge" axis="0 0 1" damping="0.1"/>
      <geom name="chassis" class="chassis" pos="0 0 0.2"/>
      <geom name="lidar_puck" class="decor" type="cylinder" size="0.05 0.03" pos="0 0 0.38"/>
      <geom name="nose" class="decor" type="box" size="0.04 0.02 0.005" pos="0.25 0 0.355"/>
      <geom name="wheel_front" class="roller" pos="0.18 0 0.06" zaxis="1 0 0"/>
      <geom name="wheel_left" class="roller" pos="-0.09 0.156 0.06" zaxis="-0.5 0.866 0"/>
      <geom name="wheel_right" class="roller" pos="-0.09 -0.156 0.06" zaxis="-0.5 -0.866 0"/>
      <site name="control_point" pos="0 0 0.25"/>
      <site name="lidar" pos="0 0 0.25"/>
      <site name="imu" pos="0 0 0.2"/>
    </body>
  </worldbody>

  <actuator>
    <motor name="force_x" class="push" joint="x"/>
    <motor name="force_y" class="push" joint="y"/>
    <position name="yaw" class="yaw_servo" joint="yaw"/>
  </actuator>

  <sensor>
    <framequat name="heading" objtype="site" objname="imu"/>
    <gyro name="gyro" site="imu"/>
    <framepos name="control_point_pos" objtype="site" objname="control_point"/>
    <framelinvel name="control_point_vel" objtype="site" objname="control_point"/>
  </sensor>
</mujoco>
