<!-- The fowm xArm 7 scene (REFERENCE.md §1). Primitives only, no shadows or reflections, so that an
     84x84 frame renders in well under a millisecond on a CPU. Task-specific bodies are spliced in at
     the TASK_WORLDBODY marker, task-specific assets at TASK_ASSETS, and what the hand holds at TASK_HAND. -->
<mujoco model="fowm_xarm7">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" gravity="0 0 -9.81" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <size memory="4M"/>

  <visual>
    <headlight active="0"/>
    <quality shadowsize="0" offsamples="0" numslices="8" numstacks="4" numquads="1"/>
    <global offwidth="1024" offheight="1024"/>
  </visual>

  <default>
    <geom solref="0.01 1" solimp="0.95 0.99 0.001" friction="1 0.005 0.0001"/>
    <default class="link">
      <geom type="capsule" contype="0" conaffinity="0" group="1" rgba="0.9 0.9 0.92 1" density="0"/>
      <joint damping="10" armature="0.1"/>
    </default>
    <default class="finger">
      <geom type="box" contype="1" conaffinity="1" condim="4" friction="1.5 0.01 0.0001" rgba="0.2 0.2 0.22 1" density="2000"/>
      <joint type="hinge" axis="1 0 0" range="0 0.85" damping="0.05" armature="0.001" solreflimit="0.002 1" solimplimit="0.99 0.999 0.001"/>
    </default>
  </default>

  <asset>
    <material name="floor" rgba="0.35 0.35 0.38 1"/>
    <material name="table" rgba="0.55 0.42 0.30 1"/>
    <material name="pedestal" rgba="0.25 0.25 0.27 1"/>
    <!--TASK_ASSETS-->
  </asset>

  <worldbody>
    <light name="key" directional="true" castshadow="false" pos="1.5 0.3 3" dir="0 0 -1" ambient="0.1 0.1 0.1" diffuse="0.3 0.3 0.3" specular="0 0 0"/>
    <light name="fill0" directional="true" castshadow="false" pos="0 -2 2" dir="0.5 1 -1" diffuse="0.15 0.15 0.15" specular="0 0 0"/>
    <light name="fill1" directional="true" castshadow="false" pos="3 2 2" dir="-1 -0.5 -1" diffuse="0.15 0.15 0.15" specular="0 0 0"/>
    <light name="fill2" directional="true" castshadow="false" pos="0 2 2" dir="0.5 -1 -1" diffuse="0.15 0.15 0.15" specular="0 0 0"/>
    <camera name="camera0" pos="0.9559 1.0 1.1" euler="-1.1 -0.6 3.4" fovy="50"/>

    <geom name="floor" type="plane" size="3 3 1" material="floor"/>
    <geom name="table" type="box" pos="1.5 0.075 0.3425" size="0.3 0.6 0.2" material="table"/>
    <geom name="pedestal" type="box" pos="1.09 0.28 0.3275" size="0.12 0.12 0.3275" material="pedestal" contype="0" conaffinity="0"/>

    <body name="link0" pos="1.09 0.28 0.655" childclass="link">
      <geom fromto="0 0 0 0 0 0.12" size="0.06"/>
      <body name="link1" pos="0 0 0.267">
        <inertial pos="0 0 0" mass="2.4" diaginertia="0.01 0.01 0.01"/>
        <joint name="joint1" axis="0 0 1" range="-6.283 6.283"/>
        <geom fromto="0 0 -0.15 0 0 0" size="0.05"/>
        <body name="link2" euler="-1.5708 0 0">
          <inertial pos="0 0 0" mass="2.0" diaginertia="0.01 0.01 0.01"/>
          <joint name="joint2" axis="0 0 1" range="-2.059 2.094"/>
          <geom fromto="0 0 0 0 -0.293 0" size="0.045"/>
          <body name="link3" pos="0 -0.293 0" euler="1.5708 0 0">
            <inertial pos="0 0 0" mass="1.5" diaginertia="0.008 0.008 0.008"/>
            <joint name="joint3" axis="0 0 1" range="-6.283 6.283"/>
            <geom fromto="0 0 0 0.0525 0 0" size="0.045"/>
            <body name="link4" pos="0.0525 0 0" euler="1.5708 0 0">
              <inertial pos="0 0 0" mass="1.3" diaginertia="0.006 0.006 0.006"/>
              <joint name="joint4" axis="0 0 1" range="-0.192 3.927"/>
              <geom fromto="0 0 0 0.0775 -0.3425 0" size="0.04"/>
              <body name="link5" pos="0.0775 -0.3425 0" euler="1.5708 0 0">
                <inertial pos="0 0 0" mass="1.0" diaginertia="0.004 0.004 0.004"/>
                <joint name="joint5" axis="0 0 1" range="-6.283 6.283"/>
                <geom fromto="0 0 -0.06 0 0 0" size="0.035"/>
                <body name="link6" euler="1.5708 0 0">
                  <inertial pos="0 0 0" mass="0.8" diaginertia="0.003 0.003 0.003"/>
                  <joint name="joint6" axis="0 0 1" range="-1.693 3.142"/>
                  <geom fromto="0 0 0 0.076 0.097 0" size="0.035"/>
                  <body name="link7" pos="0.076 0.097 0" euler="-1.5708 0 0">
                    <inertial pos="0 0 0.05" mass="0.6" diaginertia="0.002 0.002 0.002"/>
                    <joint name="joint7" axis="0 0 1" range="-6.283 6.283"/>
                    <geom type="cylinder" fromto="0 0 0 0 0 0.07" size="0.04"/>
                    <geom type="box" pos="0 0 0.08" size="0.02 0.06 0.012" rgba="0.2 0.2 0.22 1"/>
                    <site name="grasp" pos="0 0 0.16" size="0.005" rgba="1 0 0 0" group="3"/>
                    <!--TASK_HAND-->
                    <!-- Parallel-jaw gripper: per side, a knuckle hinge (the observed gripper angle, 0 open
                         .. 0.85 closed) and a finger hinge coupled to turn back by the same angle, so the
                         pad stays parallel as in the xArm's 4-bar linkage. -->
                    <body name="left_knuckle" pos="0 0.02 0.09" childclass="finger">
                      <joint name="left_knuckle_joint"/>
                      <geom type="box" pos="0 0 0.025" size="0.008 0.004 0.025" contype="0" conaffinity="0"/>
                      <body name="left_finger" pos="0 0 0.05">
                        <joint name="left_finger_joint" range="-0.85 0"/>
                        <geom name="left_pad" pos="0 0.034 0.018" size="0.012 0.004 0.02"/>
                        <geom pos="0 0.017 0.002" size="0.008 0.017 0.004" contype="0" conaffinity="0"/>
                      </body>
                    </body>
                    <body name="right_knuckle" pos="0 -0.02 0.09" childclass="finger">
                      <joint name="right_knuckle_joint" axis="-1 0 0"/>
                      <geom type="box" pos="0 0 0.025" size="0.008 0.004 0.025" contype="0" conaffinity="0"/>
                      <body name="right_finger" pos="0 0 0.05">
                        <joint name="right_finger_joint" axis="-1 0 0" range="-0.85 0"/>
                        <geom name="right_pad" pos="0 -0.034 0.018" size="0.012 0.004 0.02"/>
                        <geom pos="0 -0.017 0.002" size="0.008 0.017 0.004" contype="0" conaffinity="0"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>

    <body name="mocap" mocap="true" pos="1.28 0.295 0.735" quat="0 1 0 0"/>
    <!--TASK_WORLDBODY-->
  </worldbody>

  <equality>
    <weld body1="mocap" body2="link7" relpose="0 0 0 1 0 0 0" solref="0.02 1"/>
    <joint joint1="left_finger_joint" joint2="left_knuckle_joint" polycoef="0 -1 0 0 0" solref="0.005 1"/>
    <joint joint1="right_finger_joint" joint2="right_knuckle_joint" polycoef="0 -1 0 0 0" solref="0.005 1"/>
    <joint joint1="right_knuckle_joint" joint2="left_knuckle_joint" polycoef="0 1 0 0 0" solref="0.005 1"/>
  </equality>

  <actuator>
    <motor name="left_gripper" joint="left_knuckle_joint" gear="2" ctrlrange="-1 1"/>
    <motor name="right_gripper" joint="right_knuckle_joint" gear="2" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
