<!--
  KUKA LBR iiwa 14 R820 with a vacuum gripper, written for iil_jax from the published kinematics:
  shoulder 0.36 m above the base, upper arm 0.42 m, forearm 0.40 m, wrist-to-flange 0.126 m;
  joint limits +-170/120/170/120/170/120/175 deg; torque limits 320/320/176/176/110/40/40 N m.
  Link masses and inertias approximate the manufacturer's data (solid-cylinder inertias about
  each link's centre of mass). At q = 0 the arm points straight up and every link frame is
  aligned with the base frame.

  The arm never collides (contype = conaffinity = 0): in this task only the window panel touches
  the world. The gripper body carries the suction face, site `tcp`, 0.10 m beyond the flange; the
  panel is held through a soft weld equality declared in window_scene.xml.
-->
<mujocoinclude>
  <body name="link0" pos="0 0 0" childclass="iiwa">
    <geom class="iiwa_visual" type="cylinder" size="0.09 0.075" pos="0 0 0.075" rgba="0.35 0.35 0.38 1"/>
    <body name="link1" pos="0 0 0.1575">
      <inertial pos="0 0 0.1" mass="5.76" diaginertia="0.0333 0.0333 0.0123"/>
      <joint name="joint1" axis="0 0 1" range="-2.9671 2.9671" armature="0.25"/>
      <geom class="iiwa_visual" type="capsule" fromto="0 0 0 0 0 0.2025" size="0.07"/>
      <body name="link2" pos="0 0 0.2025">
        <inertial pos="0 0 0.1" mass="6.35" diaginertia="0.0305 0.0305 0.011"/>
        <joint name="joint2" axis="0 1 0" range="-2.0944 2.0944" armature="0.25"/>
        <geom class="iiwa_visual" type="capsule" fromto="0 0 0 0 0 0.2045" size="0.07" rgba="0.95 0.45 0.05 1"/>
        <body name="link3" pos="0 0 0.2045">
          <inertial pos="0 0 0.11" mass="3.5" diaginertia="0.025 0.0238 0.0076"/>
          <joint name="joint3" axis="0 0 1" range="-2.9671 2.9671" armature="0.15"/>
          <geom class="iiwa_visual" type="capsule" fromto="0 0 0 0 0 0.2155" size="0.06"/>
          <body name="link4" pos="0 0 0.2155">
            <inertial pos="0 0 0.09" mass="3.5" diaginertia="0.017 0.0164 0.006"/>
            <joint name="joint4" axis="0 -1 0" range="-2.0944 2.0944" armature="0.15"/>
            <geom class="iiwa_visual" type="capsule" fromto="0 0 0 0 0 0.1845" size="0.06" rgba="0.95 0.45 0.05 1"/>
            <body name="link5" pos="0 0 0.1845">
              <inertial pos="0 0 0.1" mass="3.5" diaginertia="0.01 0.0087 0.0045"/>
              <joint name="joint5" axis="0 0 1" range="-2.9671 2.9671" armature="0.1"/>
              <geom class="iiwa_visual" type="capsule" fromto="0 0 0 0 0 0.2155" size="0.055"/>
              <body name="link6" pos="0 0 0.2155">
                <inertial pos="0 0 0.0" mass="1.8" diaginertia="0.0049 0.0047 0.0036"/>
                <joint name="joint6" axis="0 1 0" range="-2.0944 2.0944" armature="0.05"/>
                <geom class="iiwa_visual" type="sphere" size="0.065" rgba="0.95 0.45 0.05 1"/>
                <body name="link7" pos="0 0 0.081">
                  <inertial pos="0 0 0.02" mass="1.2" diaginertia="0.001 0.001 0.001"/>
                  <joint name="joint7" axis="0 0 1" range="-3.0543 3.0543" armature="0.05"/>
                  <geom class="iiwa_visual" type="cylinder" size="0.045 0.0225" pos="0 0 0.0225"/>
                  <!-- flange at 0.045 above joint 7, i.e. 0.126 m beyond the wrist centre -->
                  <body name="gripper" pos="0 0 0.045">
                    <inertial pos="0 0 0.05" mass="0.8" diaginertia="0.002 0.002 0.001"/>
                    <geom class="iiwa_visual" type="cylinder" size="0.04 0.04" pos="0 0 0.04" rgba="0.2 0.2 0.2 1"/>
                    <geom class="iiwa_visual" type="cylinder" size="0.06 0.01" pos="0 0 0.09" rgba="0.1 0.1 0.1 1"/>
                    <site name="tcp" pos="0 0 0.1" size="0.01" rgba="1 0 0 1"/>
                    <!-- wrist camera on a bracket beside the flange, 10 cm off the tool axis (above it at
                         the staging pose) and 3 cm behind the flange, looking along the tool axis
                         tilted 10 deg towards it, 120 deg field of view: through the glass it sees
                         the whole rough opening from staging to nearly seated, with the cup and
                         the last link at the bottom of the image -->
                    <camera name="wrist" pos="-0.1 0 -0.03" xyaxes="0 -1 0 -0.985 0 0.174" fovy="120"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </body>
</mujocoinclude>
