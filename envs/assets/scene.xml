<!--
  The S2A2 scene: a Franka Panda on a table inside the 10 m x 10 m x 3 m acoustic room.
  Model coordinates are room coordinates (metres): the workspace centre is the room centre
  (5, 5) on the table top z = 0.75; the robot base is 0.5 m behind it at (4.5, 5, 0.75) and the
  robot faces +x. Names and numbers are documented (and exposed as constants) in envs/scene.py.

  Collision bits: static world (table, box walls) contype 1; objects contype 2 with conaffinity 7
  (they touch the world, each other and the finger pads); finger pads contype 4 (panda.xml).
  Everything else is visual only (contype = conaffinity = 0).
  Microphone arrays (visual only) are the centres of audio.arrays.sim_layout() (start angle 45 deg,
  radius 0.3 m) at the table height.
-->
<mujoco model="s2a2_scene">
    <compiler angle="radian" autolimits="true"/>
    <option timestep="0.005" iterations="5" ls_iterations="8" integrator="implicitfast">
        <flag eulerdamp="disable"/>
    </option>
    <size memory="4M"/>
    <custom>
        <!-- MJX: cull box-box pairs by bounding-sphere distance and keep the deepest contacts. -->
        <numeric name="max_geom_pairs" data="10"/>
        <numeric name="max_contact_points" data="32"/>
    </custom>
    <visual>
        <global offwidth="640" offheight="480"/>
    </visual>

    <include file="panda.xml"/>

    <default>
        <default class="static">
            <geom type="box" contype="1" conaffinity="0" group="0" condim="3" friction="1 0.005 0.0001"
                  solref="0.01 1" solimp="0.99 0.995 0.001"/>
        </default>
        <default class="decor">
            <geom contype="0" conaffinity="0" group="2" density="0"/>
        </default>
        <default class="object">
            <!-- solimp 0.95 0.99 as at the finger pads (panda.xml says why): with the table's and
                 walls' 0.99 0.995 MuJoCo averages the two (about 0.97 0.9925 on object-table
                 contacts). Nearly hard object contacts let MJX's few solver iterations jolt a
                 resting object (0.1 mm dips, read as exploratory "sound") whenever another
                 contact set changes, e.g. when the other object leaves the table. -->
            <geom type="box" size="0.02 0.02 0.02" mass="0.1" contype="2" conaffinity="7" group="0"
                  condim="3" friction="1 0.005 0.0001" solref="0.01 1" solimp="0.95 0.99 0.001"/>
        </default>
    </default>

    <asset>
        <material name="mat_floor" rgba="0.55 0.5 0.45 1"/>
        <material name="mat_table" rgba="0.78 0.68 0.52 1"/>
        <material name="mat_object" rgba="0.15 0.42 0.85 1" specular="0.4"/>
        <material name="mat_box_a" rgba="0.7 0.18 0.16 1"/>
        <material name="mat_box_a_floor" rgba="0.45 0.12 0.1 1"/>
        <material name="mat_box_b" rgba="0.16 0.6 0.25 1"/>
        <material name="mat_box_b_floor" rgba="0.1 0.38 0.16 1"/>
        <material name="mat_mic" rgba="0.1 0.1 0.1 1"/>
    </asset>

    <worldbody>
        <light name="top" pos="5 5 2.9" dir="0 0 -1" directional="false" diffuse="0.8 0.8 0.8"/>
        <camera name="front" pos="6.0 5.0 1.45" xyaxes="0 1 0 -0.573462 0 0.819232" fovy="50"/>
        <camera name="side" pos="5.0 3.85 1.35" xyaxes="1 0 0 0 0.462566 0.886585" fovy="50"/>
        <geom name="floor" class="decor" type="box" pos="5 5 -0.01" size="5 5 0.01" material="mat_floor" rgba="0.55 0.5 0.45 1"/>
        <geom name="table" class="static" pos="4.9 5 0.375" size="0.7 0.75 0.375" material="mat_table" rgba="0.78 0.68 0.52 1"/>
        <geom name="mic0" class="decor" type="ellipsoid" pos="5.212132 5.212132 0.75" size="0.045 0.045 0.012" material="mat_mic" rgba="0.1 0.1 0.1 1"/>
        <geom name="mic1" class="decor" type="ellipsoid" pos="4.787868 5.212132 0.75" size="0.045 0.045 0.012" material="mat_mic" rgba="0.14 0.1 0.1 1"/>
        <geom name="mic2" class="decor" type="ellipsoid" pos="4.787868 4.787868 0.75" size="0.045 0.045 0.012" material="mat_mic" rgba="0.1 0.14 0.1 1"/>
        <geom name="mic3" class="decor" type="ellipsoid" pos="5.212132 4.787868 0.75" size="0.045 0.045 0.012" material="mat_mic" rgba="0.1 0.1 0.14 1"/>
        <body name="box_a" pos="5.0 5.36 0.75">
            <geom name="box_a_floor" class="decor" type="box" pos="0 0 0.001" size="0.05 0.05 0.001" material="mat_box_a_floor" rgba="0.45 0.12 0.1 1"/>
            <geom name="box_a_wall_xp" class="static" pos="0.055 0 0.03" size="0.005 0.060000000000000005 0.03" material="mat_box_a" rgba="0.7 0.18 0.16 1"/>
            <geom name="box_a_wall_xn" class="static" pos="-0.055 0 0.03" size="0.005 0.060000000000000005 0.03" material="mat_box_a" rgba="0.7 0.18 0.16 1"/>
            <geom name="box_a_wall_yp" class="static" pos="0 0.055 0.03" size="0.05 0.005 0.03" material="mat_box_a" rgba="0.7 0.18 0.16 1"/>
            <geom name="box_a_wall_yn" class="static" pos="0 -0.055 0.03" size="0.05 0.005 0.03" material="mat_box_a" rgba="0.7 0.18 0.16 1"/>
        </body>
        <body name="box_b" pos="5.0 4.64 0.75">
            <geom name="box_b_floor" class="decor" type="box" pos="0 0 0.001" size="0.05 0.05 0.001" material="mat_box_b_floor" rgba="0.1 0.38 0.16 1"/>
            <geom name="box_b_wall_xp" class="static" pos="0.055 0 0.03" size="0.005 0.060000000000000005 0.03" material="mat_box_b" rgba="0.16 0.6 0.25 1"/>
            <geom name="box_b_wall_xn" class="static" pos="-0.055 0 0.03" size="0.005 0.060000000000000005 0.03" material="mat_box_b" rgba="0.16 0.6 0.25 1"/>
            <geom name="box_b_wall_yp" class="static" pos="0 0.055 0.03" size="0.05 0.005 0.03" material="mat_box_b" rgba="0.16 0.6 0.25 1"/>
            <geom name="box_b_wall_yn" class="static" pos="0 -0.055 0.03" size="0.05 0.005 0.03" material="mat_box_b" rgba="0.16 0.6 0.25 1"/>
        </body>
        <body name="obj_a" pos="5.0 5.08 0.77">
            <freejoint name="obj_a_joint"/>
            <geom name="obj_a_geom" class="object" material="mat_object" rgba="0.15 0.42 0.85 1"/>
        </body>
        <body name="obj_b" pos="5.0 4.92 0.77">
            <freejoint name="obj_b_joint"/>
            <geom name="obj_b_geom" class="object" material="mat_object" rgba="0.15 0.42 0.85 1"/>
        </body>
    </worldbody>

    <keyframe>
        <!-- Ready pose: hand 0.45 m above the table, fingers open. -->
        <key name="home" qpos="0 -0.785398 0 -2.356194 0 1.570796 0.785398 0.04 0.04
                               5.0 5.08 0.77 1 0 0 0  5.0 4.92 0.77 1 0 0 0"
             ctrl="0 -0.785398 0 -2.356194 0 1.570796 0.785398 0.04 0.04"/>
    </keyframe>
</mujoco>
