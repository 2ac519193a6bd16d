<!--
  Window-installation workcell for iil_jax: the iiwa 14 of iiwa14.xml holding a 0.5 m x 0.5 m
  window panel by suction, in front of a rough opening (the "buck").

  World frame: robot base at the origin, z up. The insertion axis is world +x: the panel is pushed
  horizontally into a wall opening centred at (y, z) = (0, 0.6), whose front face is at x = 0.80.
  The opening is lined by four jamb boxes (buck_left, buck_right, buck_head, buck_sill) of depth
  0.06 m (the panel's thickness), and a back plate (buck_stop) at which the panel seats.

  Clearance: the opening is the panel plus `clearance` in each in-plane direction (width and
  height), i.e. clearance / 2 per side when centred. The sizes below are the nominal 2 mm case;
  iil_jax.envs.scene recomputes every buck_* geom from the panel geom and the configured clearance,
  so this file and the code cannot disagree.

  Contacts: only window <-> buck_* pairs exist (contype/conaffinity bits), with stiff solref so
  penetration stays far below the clearance; the arm never collides.
-->
<mujoco model="window_installation">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="Euler" solver="Newton" iterations="8" ls_iterations="16"
          cone="pyramidal" gravity="0 0 -9.81"/>
  <size memory="8M"/>

  <visual>
    <global offwidth="640" offheight="480"/>
    <quality shadowsize="2048"/>
  </visual>

  <default>
    <default class="iiwa">
      <joint damping="2.0"/>
      <default class="iiwa_visual">
        <geom contype="0" conaffinity="0" group="2" rgba="0.85 0.85 0.87 1" density="0"/>
      </default>
    </default>
    <default class="buck">
      <geom type="box" contype="2" conaffinity="1" condim="3" friction="0.6 0.005 0.0001"
            solref="0.004 1" solimp="0.95 0.99 0.0005" rgba="0.62 0.5 0.36 1"/>
    </default>
  </default>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.32 0.34 0.36" rgb2="0.28 0.3 0.32"
             width="256" height="256"/>
    <material name="floor" texture="grid" texrepeat="8 8"/>
    <!-- translucent: the wrist camera, behind the panel, sees the buck through it -->
    <material name="glass" rgba="0.55 0.75 0.9 0.4"/>
  </asset>

  <worldbody>
    <light name="key" pos="0.3 -1.2 2.5" dir="0.2 0.5 -1" diffuse="0.8 0.8 0.8"/>
    <light name="fill" pos="1.5 1.0 1.8" dir="-0.5 -0.3 -0.6" diffuse="0.4 0.4 0.4"/>
    <geom name="floor" type="plane" size="3 3 0.1" material="floor" contype="0" conaffinity="0"/>
    <!-- close-up of the left jamb's inner edge; iil_jax.envs.scene re-aims it from the buck
         geometry (see SIDE_CAM_* there for why this view resolves the 1 mm gap) -->
    <camera name="side" pos="0.66 -0.254 0.6" xyaxes="0.0214 -0.9998 0 0 0 1" fovy="20"/>

    <include file="iiwa14.xml"/>

    <!-- the panel: a free body, frame at its centre, local z = thickness (insertion) axis,
         welded to the suction face (see <equality>); shown here seated -->
    <body name="window" pos="0.83 0 0.6" quat="0.7071068 0 0.7071068 0">
      <freejoint name="window"/>
      <geom name="window" type="box" size="0.25 0.25 0.03" mass="6.0"
            contype="1" conaffinity="2" condim="3" friction="0.3 0.005 0.0001"
            solref="0.004 1" solimp="0.95 0.99 0.0005" material="glass"/>
    </body>

    <!-- the buck: opening 0.502 m x 0.502 m (nominal 2 mm clearance), jamb depth 0.06 m -->
    <body name="buck" pos="0.83 0 0.6">
      <!-- frame at the seated panel centre -->
      <geom name="buck_left" class="buck" pos="0 -0.291 0" size="0.03 0.04 0.331"/>
      <geom name="buck_right" class="buck" pos="0 0.291 0" size="0.03 0.04 0.331"/>
      <geom name="buck_head" class="buck" pos="0 0 0.291" size="0.03 0.251 0.04"/>
      <geom name="buck_sill" class="buck" pos="0 0 -0.291" size="0.03 0.251 0.04"/>
      <!-- the stop is dark so that the gap between panel edge and jamb reads as a dark line -->
      <geom name="buck_stop" class="buck" pos="0.04 0 0" size="0.01 0.331 0.331" rgba="0.22 0.17 0.12 1"/>
      <site name="seat" pos="0 0 0" quat="0.7071068 0 0.7071068 0" size="0.01" rgba="0 1 0 1"/>
    </body>
  </worldbody>

  <equality>
    <!-- suction: a soft weld of the panel's face to the cup face; released by eq_active = 0 -->
    <weld name="suction" body1="gripper" body2="window" relpose="0 0 0.13 1 0 0 0"
          solref="0.008 1" solimp="0.9 0.95 0.001"/>
  </equality>

  <actuator>
    <motor name="joint1" joint="joint1" ctrlrange="-320 320"/>
    <motor name="joint2" joint="joint2" ctrlrange="-320 320"/>
    <motor name="joint3" joint="joint3" ctrlrange="-176 176"/>
    <motor name="joint4" joint="joint4" ctrlrange="-176 176"/>
    <motor name="joint5" joint="joint5" ctrlrange="-110 110"/>
    <motor name="joint6" joint="joint6" ctrlrange="-40 40"/>
    <motor name="joint7" joint="joint7" ctrlrange="-40 40"/>
  </actuator>
</mujoco>
