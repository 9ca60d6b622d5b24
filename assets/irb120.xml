<!--
  ABB IRB120 (irb120_3_58) for alssa_jax.

  Kinematics, masses and centres of mass follow the public ROS-Industrial description
  (abb_irb120_support), which is what the seed paper's Tables 1 and 2 are built from
  (see SPEC section 1):
  - q = 0 is the description's zero: upright, forearm along +x. Table 1's standard DH is this
    chain with theta2 = q2 - 90 deg. Joint senses are the description's.
  - link1 merges the fixed base (6.215 kg) and link 1 (3.067 kg) by the parallel-axis theorem,
    as the paper's 9.28 kg does; the merged tensor is scaled by 9.28/9.282 to the paper's mass.
  - links 2-5 carry the description's link-local CoM and inertia tensor, the tensor scaled by the
    ratio of the paper's rounded mass to the description's (3.91/3.909, 2.94/2.944, 1.33/1.328,
    0.55/0.546).
  - link6: the description's tensor (0.001 I) is a placeholder three orders too large for a
    10 g flange, so link6 is a solid cylinder r = 0.02 m, h = 0.01 m about x.
  - fullinertia order is ixx iyy izz ixy ixz iyz.
  - Joint armature (reflected motor inertia) is not in the paper. Without it link 6 alone has
    about 2e-6 kg m^2 about its axis, and the 0.5 N m disturbance plus 0.1 qdot friction blow a
    1 ms simulation up within two steps. The value below (0.1 kg m^2 each, the order an
    IRB120-class gear train reflects) is the default; alssa_jax overrides it from the config key
    plant.armature.
  - Geoms are for viewing only: massless (explicit inertials) and collision-free.
  - Contacts and constraints are disabled by the simulation config (sim.disable_constraints),
    not here, so that users can still use the joint limits.
-->
<mujoco model="irb120">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="Euler" gravity="0 0 -9.81"/>
  <default>
    <joint armature="0.1" damping="0" frictionloss="0" limited="true"/>
    <geom contype="0" conaffinity="0" group="1" rgba="0.85 0.85 0.85 1" mass="0"/>
  </default>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="1 1 0.01" rgba="0.3 0.3 0.35 1" group="0"/>
    <body name="link1" pos="0 0 0">
      <joint name="joint1" axis="0 0 1" range="-2.87979 2.87979"/>
      <inertial pos="-0.0281167 1.3982e-5 0.1321015" mass="9.28"
                fullinertia="0.0906919 0.1189200 0.0613241 -7.6310e-5 -0.0124504 7.6524e-5"/>
      <geom type="cylinder" size="0.09 0.145" pos="0 0 0.145"/>
      <body name="link2" pos="0 0 0.29">
        <joint name="joint2" axis="0 1 0" range="-1.91986 1.91986"/>
        <!-- tensor x 3.91/3.909 -->
        <inertial pos="0.00078 -0.00212 0.10124" mass="3.91"
                  fullinertia="0.06032653 0.04157963 0.02596144 9.83683e-6 5.72553e-5 -5.05099e-4"/>
        <geom type="capsule" fromto="0 0 0 0 0 0.27" size="0.05"/>
        <body name="link3" pos="0 0 0.27">
          <joint name="joint3" axis="0 1 0" range="-1.91986 1.22173"/>
          <!-- tensor x 2.94/2.944 -->
          <inertial pos="0.02281 0.00106 0.05791" mass="2.94"
                    fullinertia="0.00834471 0.01669029 0.01268115 -8.00456e-5 0.00142690 -1.81979e-4"/>
          <geom type="capsule" fromto="0 0 0 0 0 0.07" size="0.045"/>
          <body name="link4" pos="0 0 0.07">
            <joint name="joint4" axis="1 0 0" range="-2.79253 2.79253"/>
            <!-- tensor x 1.33/1.328 -->
            <inertial pos="0.2247 0.00015 0.00041" mass="1.33"
                      fullinertia="0.00285090 0.00401950 0.00526141 -2.13085e-5 -1.64598e-5 1.31534e-5"/>
            <geom type="capsule" fromto="0.05 0 0 0.302 0 0" size="0.04"/>
            <body name="link5" pos="0.302 0 0">
              <joint name="joint5" axis="0 1 0" range="-2.094395 2.094395"/>
              <!-- tensor x 0.55/0.546 -->
              <inertial pos="-0.00109 3.68e-5 6.22e-5" mass="0.55"
                        fullinertia="4.07857e-4 8.99366e-4 8.21442e-4 1.63129e-6 8.53009e-7 -1.52904e-8"/>
              <geom type="sphere" size="0.035"/>
              <body name="link6" pos="0.072 0 0">
                <joint name="joint6" axis="1 0 0" range="-6.98132 6.98132"/>
                <!-- solid cylinder r 0.02 m, h 0.01 m about x: ixx = m r^2/2, iyy = izz = m(3r^2+h^2)/12 -->
                <inertial pos="-0.00706 -0.00017 -1.32e-6" mass="0.01"
                          fullinertia="2.0e-6 1.0833e-6 1.0833e-6 0 0 0"/>
                <geom type="cylinder" size="0.02 0.005" euler="0 1.5707963 0" pos="-0.005 0 0"/>
                <site name="flange" pos="0 0 0" size="0.01"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
