<!-- The floor arena fenced by four walls around the paper10 workspace (x in [-10, 55] m, y in [-10, 40] m),
     with one pillar outside the formation's path. Walls and pillar are in geom group 1, which the lidar sees:
     they occlude, and their hits are not robots. -->
<mujoco model="walled arena">
  <compiler angle="radian" autolimits="true"/>

  <option integrator="implicitfast" timestep="0.002"/>

  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global azimuth="120" elevation="-50"/>
    <map zfar="200"/>
  </visual>

  <asset>
    <texture name="skybox" type="skybox" builtin="gradient" rgb1="0.3 0.5 0.7" rgb2="0 0 0" width="512" height="3072"/>
    <texture name="grid" type="2d" builtin="checker" mark="edge" rgb1="0.2 0.3 0.4" rgb2="0.1 0.2 0.3"
             markrgb="0.8 0.8 0.8" width="300" height="300"/>
    <material name="grid" texture="grid" texuniform="true" texrepeat="1 1" reflectance="0.1"/>
    <material name="wall" rgba="0.55 0.55 0.5 1"/>
  </asset>

  <default>
    <default class="arena">
      <default class="floor">
        <geom type="plane" group="0" friction="1.0 0.005 0.0001"/>
      </default>
      <default class="wall">
        <geom type="box" group="1" material="wall"/>
      </default>
    </default>
  </default>

  <worldbody>
    <light name="sun" pos="20 15 30" dir="0 0 -1" directional="true"/>
    <geom name="floor" class="floor" size="0 0 0.05" material="grid"/>
    <!-- half sizes: 0.1 m thick, 0.5 m high -->
    <geom name="wall_south" class="wall" pos="22.5 -10.1 0.5" size="32.7 0.1 0.5"/>
    <geom name="wall_north" class="wall" pos="22.5 40.1 0.5" size="32.7 0.1 0.5"/>
    <geom name="wall_west" class="wall" pos="-10.1 15 0.5" size="0.1 25 0.5"/>
    <geom name="wall_east" class="wall" pos="55.1 15 0.5" size="0.1 25 0.5"/>
    <geom name="pillar" class="wall" type="cylinder" pos="40 2 0.5" size="0.4 0.5"/>
  </worldbody>
</mujoco>
