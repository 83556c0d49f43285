<!-- An unbounded flat floor with a light: the arena robots are attached to (sim/plants/mujoco/). Its floor
     is in geom group 0, which the lidar masks out. -->
<mujoco model="floor arena">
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
  </asset>

  <default>
    <default class="arena">
      <default class="floor">
        <geom type="plane" group="0" friction="1.0 0.005 0.0001"/>
      </default>
    </default>
  </default>

  <worldbody>
    <light name="sun" pos="20 15 30" dir="0 0 -1" directional="true"/>
    <geom name="floor" class="floor" size="0 0 0.05" material="grid"/>
  </worldbody>
</mujoco>
