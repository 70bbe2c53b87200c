<!-- faultquad Lite3-class quadruped, written from the published figures (docs/method.md §1).
     Primitive geoms only; only the four feet collide (explicit floor pairs, see scene.xml).
     Joint order: FL, FR, HL, HR x (abd, hip, knee). qpos = 0 is the straight-down leg; the
     standing pose J_init = (0, -0.9, 1.8) per leg is the "home" keyframe of scene.xml.
     Torques come from faultquad's own PD law (faultquad.envs.env) through plain motors. -->
<mujoco model="lite3">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <joint armature="0.01" damping="0.05"/>
    <equality solref="0.008 1" solimp="0.99 0.999 0.0005 0.5 2"/>
    <geom contype="0" conaffinity="0"/>
    <default class="abd">
      <joint axis="1 0 0" range="-0.523 0.523"/>
    </default>
    <default class="hip">
      <joint axis="0 -1 0" range="-2.67 0.314"/>
    </default>
    <default class="knee">
      <joint axis="0 -1 0" range="0.524 2.792"/>
    </default>
    <default class="visual">
      <geom group="1"/>
    </default>
    <default class="foot">
      <geom type="sphere" size="0.022" mass="0.02" group="2" rgba="0.1 0.1 0.1 1"/>
    </default>
  </default>
  <worldbody>
    <body name="torso" pos="0 0 0.28">
      <freejoint name="root"/>
      <geom name="torso" class="visual" type="box" size="0.19 0.075 0.05" mass="5.61" rgba="0.85 0.85 0.9 1"/>
      <site name="imu" pos="0 0 0" size="0.01"/>
      <site name="torso_corner0" pos="0.2 0.08 -0.05" size="0.01"/>
      <site name="torso_corner1" pos="0.2 -0.08 -0.05" size="0.01"/>
      <site name="torso_corner2" pos="-0.2 0.08 -0.05" size="0.01"/>
      <site name="torso_corner3" pos="-0.2 -0.08 -0.05" size="0.01"/>
      <body name="FL_hip" pos="0.1745 0.062 0">
        <joint name="FL_abd" class="abd"/>
        <geom class="visual" type="cylinder" size="0.045 0.03" euler="0 1.5708 0" mass="0.55" rgba="0.3 0.3 0.3 1"/>
        <body name="FL_thigh" pos="0 0.0974 0">
          <joint name="FL_hip" class="hip"/>
          <geom class="visual" type="capsule" fromto="0 0 0 0 0 -0.2" size="0.022" mass="0.86" rgba="0.8 0.5 0.1 1"/>
          <body name="FL_shank" pos="0 0 -0.2">
            <joint name="FL_knee" class="knee"/>
            <site name="FL_knee_site" pos="0 0 0" size="0.025"/>
            <geom class="visual" type="capsule" fromto="0 0 0 0 0 -0.19" size="0.012" mass="0.153" rgba="0.2 0.2 0.2 1"/>
            <geom name="FL_foot" class="foot" pos="0 0 -0.21"/>
            <site name="FL_foot_site" pos="0 0 -0.21" size="0.022"/>
          </body>
        </body>
      </body>
      <body name="FR_hip" pos="0.1745 -0.062 0">
        <joint name="FR_abd" class="abd"/>
        <geom class="visual" type="cylinder" size="0.045 0.03" euler="0 1.5708 0" mass="0.55" rgba="0.3 0.3 0.3 1"/>
        <body name="FR_thigh" pos="0 -0.0974 0">
          <joint name="FR_hip" class="hip"/>
          <geom class="visual" type="capsule" fromto="0 0 0 0 0 -0.2" size="0.022" mass="0.86" rgba="0.8 0.5 0.1 1"/>
          <body name="FR_shank" pos="0 0 -0.2">
            <joint name="FR_knee" class="knee"/>
            <site name="FR_knee_site" pos="0 0 0" size="0.025"/>
            <geom class="visual" type="capsule" fromto="0 0 0 0 0 -0.19" size="0.012" mass="0.153" rgba="0.2 0.2 0.2 1"/>
            <geom name="FR_foot" class="foot" pos="0 0 -0.21"/>
            <site name="FR_foot_site" pos="0 0 -0.21" size="0.022"/>
          </body>
        </body>
      </body>
      <body name="HL_hip" pos="-0.1745 0.062 0">
        <joint name="HL_abd" class="abd"/>
        <geom class="visual" type="cylinder" size="0.045 0.03" euler="0 1.5708 0" mass="0.55" rgba="0.3 0.3 0.3 1"/>
        <body name="HL_thigh" pos="0 0.0974 0">
          <joint name="HL_hip" class="hip"/>
          <geom class="visual" type="capsule" fromto="0 0 0 0 0 -0.2" size="0.022" mass="0.86" rgba="0.8 0.5 0.1 1"/>
          <body name="HL_shank" pos="0 0 -0.2">
            <joint name="HL_knee" class="knee"/>
            <site name="HL_knee_site" pos="0 0 0" size="0.025"/>
            <geom class="visual" type="capsule" fromto="0 0 0 0 0 -0.19" size="0.012" mass="0.153" rgba="0.2 0.2 0.2 1"/>
            <geom name="HL_foot" class="foot" pos="0 0 -0.21"/>
            <site name="HL_foot_site" pos="0 0 -0.21" size="0.022"/>
          </body>
        </body>
      </body>
      <body name="HR_hip" pos="-0.1745 -0.062 0">
        <joint name="HR_abd" class="abd"/>
        <geom class="visual" type="cylinder" size="0.045 0.03" euler="0 1.5708 0" mass="0.55" rgba="0.3 0.3 0.3 1"/>
        <body name="HR_thigh" pos="0 -0.0974 0">
          <joint name="HR_hip" class="hip"/>
          <geom class="visual" type="capsule" fromto="0 0 0 0 0 -0.2" size="0.022" mass="0.86" rgba="0.8 0.5 0.1 1"/>
          <body name="HR_shank" pos="0 0 -0.2">
            <joint name="HR_knee" class="knee"/>
            <site name="HR_knee_site" pos="0 0 0" size="0.025"/>
            <geom class="visual" type="capsule" fromto="0 0 0 0 0 -0.19" size="0.012" mass="0.153" rgba="0.2 0.2 0.2 1"/>
            <geom name="HR_foot" class="foot" pos="0 0 -0.21"/>
            <site name="HR_foot_site" pos="0 0 -0.21" size="0.022"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <contact>
    <pair geom1="FL_foot" geom2="floor"/>
    <pair geom1="FR_foot" geom2="floor"/>
    <pair geom1="HL_foot" geom2="floor"/>
    <pair geom1="HR_foot" geom2="floor"/>
  </contact>
  <!-- Motor locks: one joint equality per motor, inactive by default. faultquad.envs.env turns
       them on per environment (data.eq_active) and sets the held angle (eq_data[:, 0], relative
       to qpos0 = 0), so a locked joint is held mechanically, whatever the torque. -->
  <equality>
    <joint name="lock_FL_abd" joint1="FL_abd" polycoef="0 0 0 0 0" active="false"/>
    <joint name="lock_FL_hip" joint1="FL_hip" polycoef="0 0 0 0 0" active="false"/>
    <joint name="lock_FL_knee" joint1="FL_knee" polycoef="0 0 0 0 0" active="false"/>
    <joint name="lock_FR_abd" joint1="FR_abd" polycoef="0 0 0 0 0" active="false"/>
    <joint name="lock_FR_hip" joint1="FR_hip" polycoef="0 0 0 0 0" active="false"/>
    <joint name="lock_FR_knee" joint1="FR_knee" polycoef="0 0 0 0 0" active="false"/>
    <joint name="lock_HL_abd" joint1="HL_abd" polycoef="0 0 0 0 0" active="false"/>
    <joint name="lock_HL_hip" joint1="HL_hip" polycoef="0 0 0 0 0" active="false"/>
    <joint name="lock_HL_knee" joint1="HL_knee" polycoef="0 0 0 0 0" active="false"/>
    <joint name="lock_HR_abd" joint1="HR_abd" polycoef="0 0 0 0 0" active="false"/>
    <joint name="lock_HR_hip" joint1="HR_hip" polycoef="0 0 0 0 0" active="false"/>
    <joint name="lock_HR_knee" joint1="HR_knee" polycoef="0 0 0 0 0" active="false"/>
  </equality>
  <actuator>
    <motor name="FL_abd" joint="FL_abd" ctrlrange="-24 24"/>
    <motor name="FL_hip" joint="FL_hip" ctrlrange="-24 24"/>
    <motor name="FL_knee" joint="FL_knee" ctrlrange="-36 36"/>
    <motor name="FR_abd" joint="FR_abd" ctrlrange="-24 24"/>
    <motor name="FR_hip" joint="FR_hip" ctrlrange="-24 24"/>
    <motor name="FR_knee" joint="FR_knee" ctrlrange="-36 36"/>
    <motor name="HL_abd" joint="HL_abd" ctrlrange="-24 24"/>
    <motor name="HL_hip" joint="HL_hip" ctrlrange="-24 24"/>
    <motor name="HL_knee" joint="HL_knee" ctrlrange="-36 36"/>
    <motor name="HR_abd" joint="HR_abd" ctrlrange="-24 24"/>
    <motor name="HR_hip" joint="HR_hip" ctrlrange="-24 24"/>
    <motor name="HR_knee" joint="HR_knee" ctrlrange="-36 36"/>
  </actuator>
</mujoco>
