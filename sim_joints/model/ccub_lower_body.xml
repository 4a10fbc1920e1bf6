<!--
  cCub lower body, sagittal pitch joints only: pelvis + two legs with hip, knee and ankle pitch.

  Read by sim_joints.physics.CcubPhysics; the numbers and their reasons are also tabulated in
  sim_joints/README.md. Units: SI (m, kg, kg m^2, s, N m, N m s/rad).

  Frames: world x forward, y to the robot's left, z up (right-handed). All six pitch axes are
  "0 -1 0", i.e. they point to the robot's RIGHT. That is what the sign convention of
  configs/ccub.toml requires in a right-handed frame with x forward: hip flexion (thigh
  forward) positive, knee flexion negative, ankle dorsiflexion (toes up) positive, so that a
  flat-footed squat is (hip, knee, ankle) = (+a, -2a, +a). (ccub.toml's comment says the axes
  point to the left; with x forward and z up a rotation about +y moves a hanging leg backward,
  so the stated signs need the axis to the right. tests/test_physics.py checks the signs.)
  The other DoFs of each leg (hip roll/yaw, ankle roll) are not modelled: fixed at zero, their
  actuators lumped into the segment masses.

  Geometry (paper: 0.676 m from the soles to the hip axes; 18.3 kg):
    hip axes -> knee axis   0.300 m   (thigh; equal to the shank, so (+a,-2a,+a) keeps the
    knee axis -> ankle axis 0.300 m    hip over the ankle and the foot flat)
    ankle axis -> sole      0.076 m   (ankle roll group + force/torque sensor + 30 mm sole plate)
    total                   0.676 m   in the zero pose
    hip axes 0.07 m either side of the pelvis centre line (0.14 m apart; feet 0.09 m wide).
  Thigh and shank lengths follow Winter's anthropometric table (thigh 0.245 H, shank 0.246 H,
  i.e. equal); the ankle height is taller than a human's (0.039 H) because of the ankle drives.

  Masses (total 18.3 kg without the payload):
    foot  0.7 kg x 2   sole plate, ankle-roll group, F/T sensor; COM 1 cm ahead of and 4.5 cm
                       below the ankle axis (the drives sit over the ankle, the plate is light)
    shank 1.3 kg x 2   ankle pitch drive, knee housing; COM 0.433 L below the knee (Winter)
    thigh 2.1 kg x 2   knee drive, hip roll/yaw groups; COM 0.433 L below the hip (Winter)
    pelvis 10.1 kg     the rest: pelvis, hip pitch drives, waist, electronics
  A robot's legs carry their actuators, so they are heavier relative to the body than a
  human's (Winter: legs 32 % of body mass; here 45 %); the pelvis carries the remainder.
  Pitch inertias about the segment COM use Winter's radii of gyration (thigh 0.323 L, shank
  0.302 L); the long-axis inertia is that of a 50 mm (thigh) / 40 mm (shank) radius cylinder;
  foot and pelvis are solid boxes of their bounding size. Only the pitch (y) inertias and the
  masses matter for the motion modelled here (the pelvis only slides vertically).

  Joints (the same for all six pitch joints):
    armature     0.030 kg m^2  reflected rotor inertia: rotor + wave generator ~3e-6 kg m^2
                               through a 100:1 harmonic drive, N^2 J = 1e4 * 3e-6. It also makes
                               the paper's Mbar = 0.037 kg m^2 meet TDC's condition
                               ||I - M^-1 Mbar|| < 1 at the light ankle (M ~ 0.034 kg m^2).
    damping      1.0 N m s/rad viscous loss of a small harmonic drive at the output (order of
                               magnitude of data-sheet no-load running-torque curves)
    frictionloss 2.0 N m       dry (Coulomb) friction of gear, bearings and seals at the output.
                               The paper's RMS torques hung in the air (Table I: 5.3-5.5 /
                               3.7-4.0 / 4.3-4.4 N m, slow) are well above what gravity and inertia need here
                               (~1 N m RMS), so the real joints' losses are not small; with
                               these values the model needs 2.8 / 2.6 / 2.0 N m RMS on the slow
                               trajectory (see sim_joints/README.md)
    range                      mechanical stops 0.1 rad beyond the software limits of ccub.toml
  The series elasticity of cCub's joints is not modelled: the boards' torque loops close
  around it and the daemon sees a torque source.

  Hanging and ground contact: the pelvis has one DoF, a vertical slide "pelvis_z" whose value
  is the height of the hip axes above the ground (ref = body height). Its LOWER LIMIT is the
  hanger: a rope from a crane, i.e. a one-sided stop. Hung, the stop is at 0.776 m (soles
  10 cm above the ground in the zero pose) and carries the robot's weight. To place the robot
  on the ground CcubPhysics lowers the stop at crane speed until it is far below the squat
  (the rope goes slack once the feet carry the weight); to lift off it raises the stop, which
  takes up the slack and pulls the pelvis up. solreflimit is stiffer than the default so the
  hung pelvis sags by well under a millimetre.

  Payload: body "payload" (a 150 x 150 x 19 mm steel plate on the pelvis, 3.3 kg) is rigidly
  fixed to the pelvis; here its mass is 0 (detached). CcubPhysics.set_payload(True) writes the
  mass and inertia given by the custom numerics payload_mass_kg / payload_inertia_kgm2.

  Actuators: one torque motor per joint, gear 1, +-100 N m (saturation is the boards' job).
  Timestep 0.5 ms with the implicitfast integrator; the emulator takes 2 sub-steps per 1 ms
  control period (see sim_joints/README.md for the energy and cost measurements).
-->
<mujoco model="ccub_lower_body">
  <compiler angle="radian" autolimits="true"/>

  <option timestep="0.0005" integrator="implicitfast">
    <flag energy="enable"/>
  </option>

  <size memory="2M"/>

  <custom>
    <numeric name="payload_mass_kg" data="3.3"/>
    <!-- solid steel plate 0.15 x 0.15 x 0.019 m: m (b^2 + c^2) / 12 about x, y, z -->
    <numeric name="payload_inertia_kgm2" data="0.006287 0.006287 0.012375"/>
  </custom>

  <default>
    <!-- no self-collision: only the soles touch the floor -->
    <geom contype="0" conaffinity="0" group="1" rgba="0.6 0.6 0.65 1"/>
    <joint type="hinge" axis="0 -1 0" armature="0.03" damping="1.0" frictionloss="2.0"/>
    <motor gear="1" ctrlrange="-100 100" forcerange="-100 100"/>
    <default class="sole">
      <geom type="box" size="0.1 0.045 0.015" contype="1" conaffinity="0" condim="3"
            friction="1.0 0.005 0.0001" group="0" rgba="0.2 0.2 0.2 1"/>
    </default>
  </default>

  <worldbody>
    <light pos="0 -1.5 2" dir="0 1 -1"/>
    <geom name="floor" type="plane" size="3 3 0.05" contype="1" conaffinity="1" condim="3"
          friction="1.0 0.005 0.0001" group="0" rgba="0.8 0.8 0.8 1"/>

    <!-- pelvis frame = midpoint between the hip axes -->
    <body name="pelvis" pos="0 0 0.776">
      <joint name="pelvis_z" type="slide" axis="0 0 1" ref="0.776" range="0.776 2.0"
             armature="0" damping="0" frictionloss="0" solreflimit="0.005 1"/>
      <!-- 10.1 kg, COM 8 cm above the hip axes, box 0.16 x 0.24 x 0.20 m -->
      <inertial pos="0 0 0.08" mass="10.1" diaginertia="0.08215 0.05521 0.07003"/>
      <geom name="pelvis" type="box" size="0.08 0.12 0.10" pos="0 0 0.08"/>

      <body name="payload" pos="0 0 0.1895">
        <!-- detached: mass 0; see the custom numerics for the attached values -->
        <inertial pos="0 0 0" mass="0" diaginertia="0 0 0"/>
        <geom name="payload" type="box" size="0.075 0.075 0.0095" rgba="0.5 0.3 0.2 0.5"/>
      </body>

      <!-- RIGHT leg (y < 0) -->
      <body name="r_thigh" pos="0 -0.07 0">
        <joint name="r_hip_pitch" range="-0.8 2.0"/>
        <inertial pos="0 0 -0.13" mass="2.1" diaginertia="0.01972 0.01972 0.002625"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.04"/>
        <body name="r_shank" pos="0 0 -0.3">
          <joint name="r_knee" range="-2.1 0.15"/>
          <inertial pos="0 0 -0.13" mass="1.3" diaginertia="0.01067 0.01067 0.00104"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.035"/>
          <body name="r_foot" pos="0 0 -0.3">
            <joint name="r_ankle_pitch" range="-0.8 0.8"/>
            <inertial pos="0.01 0 -0.045" mass="0.7" diaginertia="0.000809 0.00267 0.002806"/>
            <!-- sole: 0.20 x 0.09 x 0.03 m, 13 cm ahead of / 7 cm behind the ankle axis -->
            <geom name="r_sole" class="sole" pos="0.03 0 -0.061"/>
          </body>
        </body>
      </body>

      <!-- LEFT leg (y > 0), the mirror image -->
      <body name="l_thigh" pos="0 0.07 0">
        <joint name="l_hip_pitch" range="-0.8 2.0"/>
        <inertial pos="0 0 -0.13" mass="2.1" diaginertia="0.01972 0.01972 0.002625"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.04"/>
        <body name="l_shank" pos="0 0 -0.3">
          <joint name="l_knee" range="-2.1 0.15"/>
          <inertial pos="0 0 -0.13" mass="1.3" diaginertia="0.01067 0.01067 0.00104"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.035"/>
          <body name="l_foot" pos="0 0 -0.3">
            <joint name="l_ankle_pitch" range="-0.8 0.8"/>
            <inertial pos="0.01 0 -0.045" mass="0.7" diaginertia="0.000809 0.00267 0.002806"/>
            <geom name="l_sole" class="sole" pos="0.03 0 -0.061"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="r_hip_pitch" joint="r_hip_pitch"/>
    <motor name="r_knee" joint="r_knee"/>
    <motor name="r_ankle_pitch" joint="r_ankle_pitch"/>
    <motor name="l_hip_pitch" joint="l_hip_pitch"/>
    <motor name="l_knee" joint="l_knee"/>
    <motor name="l_ankle_pitch" joint="l_ankle_pitch"/>
  </actuator>
</mujoco>
