<!--
  Franka Emika Panda, written for this project from Franka's published kinematics and limits
  (Craig's modified DH table, joint ranges, joint torques). No files from elsewhere.

  Body frames: body linkI is the DH frame of joint I; its pose in the parent is
  RotX(alpha) * TransX(a) * TransZ(d), i.e. pos = (a, -sin(alpha) d, cos(alpha) d) and
  quat = (cos(alpha/2), sin(alpha/2), 0, 0); every hinge turns about the body's z axis.
  tests/envs/test_assets.py checks this against a numpy DH forward kinematics.

  Geoms: arm links are visual capsules/boxes only (contype = conaffinity = 0). The only
  colliding robot geoms are the two box finger pads. Every geom has a material (mjx.ray needs
  one) and its own rgba. No cylinders (MJX has no cylinder ray / cylinder-box collision).

  Masses: Franka's identified link masses; inertias are those of 6 cm radius rods of the link
  length (plausible, not identified). Armature 0.1 on arm joints as in common Panda models.

  Actuators: 7 joint position servos (kp 4500 / kv 450 on joints 1-4, 2000 / 200 on 5-7; force
  limits 87 N m / 12 N m) and one position servo per finger (ctrl = finger opening in metres).
  The base (link0) stands at room coordinates (4.5, 5, 0.75): the table top of scene.xml,
  0.5 m behind the workspace centre (5, 5).
-->
<mujoco model="panda">
    <compiler angle="radian" autolimits="true"/>
    <default>
        <default class="panda">
            <joint armature="0.1" damping="1"/>
            <geom contype="0" conaffinity="0" group="1"/>
            <default class="visual">
                <geom type="capsule" contype="0" conaffinity="0" group="1" density="0"/>
            </default>
            <default class="arm_big">
                <joint type="hinge" axis="0 0 1" armature="0.1" damping="1"/>
                <position kp="4500" kv="450" forcerange="-87 87"/>
            </default>
            <default class="arm_small">
                <joint type="hinge" axis="0 0 1" armature="0.1" damping="1"/>
                <position kp="2000" kv="200" forcerange="-12 12"/>
            </default>
            <default class="finger">
                <joint type="slide" range="0 0.04" armature="0.1" damping="5"/>
                <position kp="300" kv="20" forcerange="-100 100" ctrlrange="0 0.04"/>
            </default>
            <!-- Finger pads: contype 4 (robot), collide with objects (conaffinity bit 4).
                 solimp 0.95 0.99 (not the 0.99 0.995 of the objects and the table): a cube squeezed
                 between two position-servoed pads is a stiff closed loop, and a nearly hard
                 contact (impedance d near 1, regulariser R ~ (1 - d) / d) makes every error of
                 an unconverged solver step a large force error. MJX stops after `iterations`
                 Newton steps in float32; with d = 0.99 it ejected the held cube in about half of
                 the expert's episodes at iterations 5 / ls_iterations 8 (penetration spikes of
                 1-4 mm, then the cube spun out of the grasp), while MuJoCo C (float64) held it.
                 With d = 0.95 at the pads (priority 1: their parameters govern pad contacts) MJX
                 holds every grasp at 5 / 8; penetration stays about 0.1 mm. -->
            <default class="pad">
                <geom type="box" contype="4" conaffinity="0" group="0" condim="3" friction="1 0.005 0.0001"
                      solref="0.01 1" solimp="0.95 0.99 0.001" density="0" priority="1"/>
            </default>
        </default>
    </default>

    <asset>
        <material name="mat_link" rgba="0.92 0.92 0.94 1" specular="0.3"/>
        <material name="mat_link_alt" rgba="0.72 0.74 0.78 1" specular="0.3"/>
        <material name="mat_base" rgba="0.6 0.62 0.66 1" specular="0.3"/>
        <material name="mat_hand" rgba="0.35 0.36 0.4 1"/>
        <material name="mat_hand_alt" rgba="0.18 0.18 0.2 1"/>
        <material name="mat_finger" rgba="0.12 0.12 0.14 1"/>
        <material name="mat_pad" rgba="0.95 0.55 0.1 1"/>
    </asset>

    <worldbody>
        <body name="link0" childclass="panda" pos="4.5 5 0.75">
            <inertial pos="-0.04 0 0.06" mass="2.9" diaginertia="0.01 0.01 0.01"/>
            <geom name="link0_foot" class="visual" type="box" pos="-0.03 0 0.02" size="0.11 0.09 0.02" material="mat_base" rgba="0.6 0.62 0.66 1"/>
            <geom name="link0_shell" class="visual" fromto="0 0 0.04 0 0 0.28" size="0.06" material="mat_base" rgba="0.6 0.62 0.66 1"/>
        <body name="link1" pos="0 0 0.333" quat="1 0 0 0">
            <inertial pos="0 0 0" mass="4.97" diaginertia="0.008615 0.008615 0.008946"/>
            <joint name="joint1" range="-2.8973 2.8973" class="arm_big"/>
            <geom name="link1_housing" class="visual" fromto="0 0 -0.055 0 0 0.055" size="0.058" material="mat_link" rgba="0.92 0.92 0.94 1"/>
            <body name="link2" pos="0 0 0" quat="0.707107 -0.707107 0 0">
                <inertial pos="0 -0.158 0" mass="0.646" diaginertia="0.005957 0.005957 0.005957"/>
                <joint name="joint2" range="-1.7628 1.7628" class="arm_big"/>
                <geom name="link2_housing" class="visual" fromto="0 0 -0.055 0 0 0.055" size="0.058" material="mat_link_alt" rgba="0.72 0.74 0.78 1"/>
                <geom name="link2_shell" class="visual" fromto="0 0 0 0 -0.316 0" size="0.05" material="mat_link_alt" rgba="0.72 0.74 0.78 1"/>
                <body name="link3" pos="0 -0.316 0" quat="0.707107 0.707107 0 0">
                    <inertial pos="0.04125 0 0" mass="3.228" diaginertia="0.005595 0.005595 0.005595"/>
                    <joint name="joint3" range="-2.8973 2.8973" class="arm_big"/>
                    <geom name="link3_housing" class="visual" fromto="0 0 -0.055 0 0 0.055" size="0.058" material="mat_link" rgba="0.92 0.92 0.94 1"/>
                    <geom name="link3_shell" class="visual" fromto="0 0 0 0.0825 0 0" size="0.05" material="mat_link" rgba="0.92 0.92 0.94 1"/>
                    <body name="link4" pos="0.0825 0 0" quat="0.707107 0.707107 0 0">
                        <inertial pos="-0.04125 0.192 0" mass="3.587" diaginertia="0.04934 0.04934 0.04934"/>
                        <joint name="joint4" range="-3.0718 -0.0698" class="arm_big"/>
                        <geom name="link4_housing" class="visual" fromto="0 0 -0.055 0 0 0.055" size="0.058" material="mat_link_alt" rgba="0.72 0.74 0.78 1"/>
                        <geom name="link4_shell" class="visual" fromto="0 0 0 -0.0825 0.384 0" size="0.05" material="mat_link_alt" rgba="0.72 0.74 0.78 1"/>
                        <body name="link5" pos="-0.0825 0.384 0" quat="0.707107 -0.707107 0 0">
                            <inertial pos="0 0 0" mass="1.226" diaginertia="0.002125 0.002125 0.002207"/>
                            <joint name="joint5" range="-2.8973 2.8973" class="arm_small"/>
                            <geom name="link5_housing" class="visual" fromto="0 0 -0.055 0 0 0.055" size="0.048" material="mat_link" rgba="0.92 0.92 0.94 1"/>
                            <body name="link6" pos="0 0 0" quat="0.707107 0.707107 0 0">
                                <inertial pos="0.044 0 0" mass="1.666" diaginertia="0.002888 0.002888 0.002888"/>
                                <joint name="joint6" range="-0.0175 3.7525" class="arm_small"/>
                                <geom name="link6_housing" class="visual" fromto="0 0 -0.055 0 0 0.055" size="0.048" material="mat_link_alt" rgba="0.72 0.74 0.78 1"/>
                                <geom name="link6_shell" class="visual" fromto="0 0 0 0.088 0 0" size="0.042" material="mat_link_alt" rgba="0.72 0.74 0.78 1"/>
                                <body name="link7" pos="0.088 0 0" quat="0.707107 0.707107 0 0">
                                    <inertial pos="0 0 0.0535" mass="0.735" diaginertia="0.001363 0.001363 0.001363"/>
                                    <joint name="joint7" range="-2.8973 2.8973" class="arm_small"/>
                                    <geom name="link7_housing" class="visual" fromto="0 0 -0.055 0 0 0.055" size="0.048" material="mat_link" rgba="0.92 0.92 0.94 1"/>
                                    <geom name="link7_shell" class="visual" fromto="0 0 0 0 0 0.107" size="0.042" material="mat_link" rgba="0.92 0.92 0.94 1"/>
                                        <site name="flange" pos="0 0 0.107" size="0.005" group="4"/>
                                        <!-- Hand: 0.107 m past joint 7 (the flange), rotated -45 deg about z. -->
                                        <body name="hand" pos="0 0 0.107" quat="0.92388 0 0 -0.382683">
                                            <inertial pos="0 0 0.04" mass="0.73" diaginertia="0.0025 0.0005 0.0025"/>
                                            <geom name="hand_body" class="visual" type="box" pos="0 0 0.03" size="0.025 0.095 0.028" material="mat_hand" rgba="0.35 0.36 0.4 1"/>
                                            <geom name="hand_mount" class="visual" type="box" pos="0 0 0.008" size="0.035 0.035 0.008" material="mat_hand_alt" rgba="0.18 0.18 0.2 1"/>
                                            <!-- End-effector site: the fingertip centre, 0.1034 m past the hand frame. -->
                                            <site name="ee" pos="0 0 0.1034" size="0.006" rgba="1 0 0 1" group="4"/>
                                            <!-- Fingers slide along the hand's +y (left) and -y (right); joint value = distance of
                                                 the pad's inner face from the hand's centre plane (0 closed, 0.04 open). -->
                                            <body name="left_finger" pos="0 0 0.0584">
                                                <inertial pos="0 0.01 0.025" mass="0.05" diaginertia="2e-5 2e-5 1e-5"/>
                                                <joint name="finger_left" class="finger" axis="0 1 0"/>
                                                <geom name="left_finger_body" class="visual" type="box" pos="0 0.014 0.017" size="0.01 0.006 0.017" material="mat_finger" rgba="0.12 0.12 0.14 1"/>
                                                <geom name="left_pad" class="pad" pos="0 0.005 0.045" size="0.009 0.005 0.012" material="mat_pad" rgba="0.95 0.55 0.1 1"/>
                                            </body>
                                            <body name="right_finger" pos="0 0 0.0584">
                                                <inertial pos="0 -0.01 0.025" mass="0.05" diaginertia="2e-5 2e-5 1e-5"/>
                                                <joint name="finger_right" class="finger" axis="0 -1 0"/>
                                                <geom name="right_finger_body" class="visual" type="box" pos="0 -0.014 0.017" size="0.01 0.006 0.017" material="mat_finger" rgba="0.14 0.12 0.12 1"/>
                                                <geom name="right_pad" class="pad" pos="0 -0.005 0.045" size="0.009 0.005 0.012" material="mat_pad" rgba="0.9 0.7 0.1 1"/>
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
    </worldbody>

    <actuator>
        <position name="act_joint1" class="arm_big" joint="joint1" ctrlrange="-2.8973 2.8973"/>
        <position name="act_joint2" class="arm_big" joint="joint2" ctrlrange="-1.7628 1.7628"/>
        <position name="act_joint3" class="arm_big" joint="joint3" ctrlrange="-2.8973 2.8973"/>
        <position name="act_joint4" class="arm_big" joint="joint4" ctrlrange="-3.0718 -0.0698"/>
        <position name="act_joint5" class="arm_small" joint="joint5" ctrlrange="-2.8973 2.8973"/>
        <position name="act_joint6" class="arm_small" joint="joint6" ctrlrange="-0.0175 3.7525"/>
        <position name="act_joint7" class="arm_small" joint="joint7" ctrlrange="-2.8973 2.8973"/>
        <position name="act_finger_left" class="finger" joint="finger_left"/>
        <position name="act_finger_right" class="finger" joint="finger_right"/>
    </actuator>
</mujoco>
