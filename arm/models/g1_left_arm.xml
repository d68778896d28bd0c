<!--
  Unitree G1 (29-DOF rev 1.0) left arm, torso fixed, written by scripts/build_arm_mjcf.py
  from shared/reference/g1_left_arm_chain.json. Do not edit by hand.
  Frame: pelvis = world; x forward, y left, z up. Waist joints held at 0 (no joint).
  Joint limits: paper tab:joint_limits [rad]. Torque limits [N m]: reference README.
  Armature [kg m^2]: Menagerie G1 rotor inertias. Damping 0.05 N m s/rad and
  friction loss 0.1 N m: plausible, not identified (see the script's docstring).
  End-effector: origin of left_wrist_yaw_link (site left_ee).
  Geometry: capsules between joint origins, visual only (contype/conaffinity 0).
-->
<mujoco model="g1_left_arm">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast"/>
  <default>
    <joint damping="0.05" frictionloss="0.1"/>
    <geom contype="0" conaffinity="0" density="0"/>
    <default class="link">
      <geom type="capsule" size="0.02" rgba="0.7 0.7 0.75 1"/>
    </default>
    <default class="hand">
      <geom type="capsule" size="0.025" rgba="0.9 0.5 0.2 1"/>
    </default>
  </default>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1"/>
    <body name="pelvis" pos="0 0 0">
      <geom class="link" type="sphere" size="0.06" rgba="0.3 0.3 0.35 1"/>
      <body name="waist_yaw_link" pos="0 0 0" quat="1 0 0 0">
        <inertial pos="0.003494 0.000233 0.018034" quat="0.289697 0.591001 -0.337795 0.672821" mass="0.214" diaginertia="0.000163531 0.000107714 0.000102205"/>
        <geom class="link" fromto="0 0 0 -0.0039635 0 0.044"/>
        <body name="waist_roll_link" pos="-0.0039635 0 0.044" quat="1 0 0 0">
          <inertial pos="0 2.3e-05 0" quat="0.5 0.5 -0.5 0.5" mass="0.086" diaginertia="8.245e-06 7.079e-06 6.339e-06"/>
          <body name="torso_link" pos="0 0 0" quat="1 0 0 0">
            <inertial pos="0.0020316 0.0003397 0.184568" quat="0.9998026 -6.03e-05 0.0198256 0.0013199" mass="7.818" diaginertia="0.121847 0.109825 0.0273735"/>
            <geom class="link" fromto="0 0 0 0.0039563 0.10022 0.24778"/>
            <body name="left_shoulder_pitch_link" pos="0.0039563 0.10022 0.24778" quat="0.9902641 0.139201 1.39e-05 -9.87e-05">
              <inertial pos="0 0.035892 -0.011628" quat="0.6541519 0.0130458 -0.326267 0.6822499" mass="0.718" diaginertia="0.000465864 0.000432842 0.000406394"/>
              <joint name="left_shoulder_pitch_joint" axis="0 1 0" range="-3.089 2.67" armature="0.003609725" actuatorfrcrange="-25.0 25.0"/>
              <geom class="link" fromto="0 0 0 0 0.038 -0.013831"/>
              <body name="left_shoulder_roll_link" pos="0 0.038 -0.013831" quat="0.9902682 -0.139172 0 0">
                <inertial pos="-0.000227 0.00727 -0.063243" quat="0.701256 -0.0196223 -0.0071032 0.712604" mass="0.643" diaginertia="0.000691311 0.000618011 0.000388977"/>
                <joint name="left_shoulder_roll_joint" axis="1 0 0" range="-1.588 2.252" armature="0.003609725" actuatorfrcrange="-25.0 25.0"/>
                <geom class="link" fromto="0 0 0 0 0.00624 -0.1032"/>
                <body name="left_shoulder_yaw_link" pos="0 0.00624 -0.1032" quat="1 0 0 0">
                  <inertial pos="0.010773 -0.002949 -0.072009" quat="0.7168787 -0.0964829 -0.0679942 0.6871337" mass="0.734" diaginertia="0.00106187 0.00103217 0.000400661"/>
                  <joint name="left_shoulder_yaw_joint" axis="0 0 1" range="-2.618 2.618" armature="0.003609725" actuatorfrcrange="-25.0 25.0"/>
                  <geom class="link" fromto="0 0 0 0.015783 0 -0.080518"/>
                  <body name="left_elbow_link" pos="0.015783 0 -0.080518" quat="1 0 0 0">
                    <inertial pos="0.064956 0.004454 -0.010062" quat="0.5417652 0.6361323 0.3888212 0.3881292" mass="0.6" diaginertia="0.000443035 0.000421612 0.000259353"/>
                    <joint name="left_elbow_joint" axis="0 1 0" range="-1.047 2.094" armature="0.003609725" actuatorfrcrange="-25.0 25.0"/>
                    <geom class="link" fromto="0 0 0 0.1 0.0018879 -0.01"/>
                    <body name="left_wrist_roll_link" pos="0.1 0.0018879 -0.01" quat="1 0 0 0">
                      <inertial pos="0.0171394 0.0005376 5e-07" quat="0.5753384 0.4116673 -0.5749064 0.4110943" mass="0.085445" diaginertia="5.48211e-05 4.96646e-05 3.57798e-05"/>
                      <joint name="left_wrist_roll_joint" axis="1 0 0" range="-1.972 1.972" armature="0.003609725" actuatorfrcrange="-25.0 25.0"/>
                      <geom class="link" fromto="0 0 0 0.038 0 0"/>
                      <body name="left_wrist_pitch_link" pos="0.038 0 0" quat="1 0 0 0">
                        <inertial pos="0.0229999 -0.0011168 -0.0011166" quat="0.2499978 0.6613625 0.2930358 0.6436076" mass="0.48405" diaginertia="0.000430353 0.000429873 0.000164648"/>
                        <joint name="left_wrist_pitch_joint" axis="0 1 0" range="-1.614 1.614" armature="0.00425" actuatorfrcrange="-5.0 5.0"/>
                        <geom class="link" fromto="0 0 0 0.046 0 0"/>
                        <body name="left_wrist_yaw_link" pos="0.046 0 0" quat="1 0 0 0">
                          <inertial pos="0.0708244 0.0001917 0.0016174" quat="0.5105708 0.5262948 0.4680779 0.4931879" mass="0.254576" diaginertia="0.000646113 0.000559993 0.000147566"/>
                          <joint name="left_wrist_yaw_joint" axis="0 0 1" range="-1.614 1.614" armature="0.00425" actuatorfrcrange="-5.0 5.0"/>
                          <geom class="hand" fromto="0 0 0 0.1 0 0"/>
                          <site name="left_ee" pos="0 0 0" size="0.01"/>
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
    </body>
  </worldbody>
  <actuator>
    <motor name="left_shoulder_pitch" joint="left_shoulder_pitch_joint" ctrlrange="-25.0 25.0"/>
    <motor name="left_shoulder_roll" joint="left_shoulder_roll_joint" ctrlrange="-25.0 25.0"/>
    <motor name="left_shoulder_yaw" joint="left_shoulder_yaw_joint" ctrlrange="-25.0 25.0"/>
    <motor name="left_elbow" joint="left_elbow_joint" ctrlrange="-25.0 25.0"/>
    <motor name="left_wrist_roll" joint="left_wrist_roll_joint" ctrlrange="-25.0 25.0"/>
    <motor name="left_wrist_pitch" joint="left_wrist_pitch_joint" ctrlrange="-5.0 5.0"/>
    <motor name="left_wrist_yaw" joint="left_wrist_yaw_joint" ctrlrange="-5.0 5.0"/>
  </actuator>
</mujoco>
