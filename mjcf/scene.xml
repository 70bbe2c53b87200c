<!-- faultquad default scene: the Lite3-class robot on a flat floor.
     MJX-oriented solver settings (docs/method.md §1): physics dt = 0.004 s, Newton with few
     iterations, Euler integration with eulerdamp disabled (joint damping is small and the
     PD damping is applied as an explicit torque). -->
<mujoco model="faultquad_scene">
  <include file="lite3.xml"/>
  <option timestep="0.004" iterations="4" ls_iterations="8" solver="Newton" cone="pyramidal">
    <flag eulerdamp="disable"/>
  </option>
  <visual>
    <global offwidth="640" offheight="480"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.25 0.3 0.35" rgb2="0.35 0.4 0.45" width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.1"/>
  </asset>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" material="grid" contype="0" conaffinity="0" friction="0.8 0.02 0.01"/>
  </worldbody>
  <keyframe>
    <key name="home" qpos="0 0 0.2769 1 0 0 0 0 -0.9 1.8 0 -0.9 1.8 0 -0.9 1.8 0 -0.9 1.8"/>
  </keyframe>
</mujoco>
