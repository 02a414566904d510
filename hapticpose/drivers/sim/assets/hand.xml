<!--
  Two-finger underactuated hand (OpenHand Model-O style) with FlX-finger pads, planar.

  Units: metres, kilograms, seconds. The hand works in the x-y plane (z is out of the plane):
  x lateral (finger 1 on the -x side), y along the fingers, away from the palm. Gravity points
  along +y (the hand points down, so a released object falls out past the fingertips).
  Every number is explained in README.md next to this file.

  Per finger: a servo spool (slide joint, metres of tendon wound, heavy armature = the gearbox's
  reflected inertia) driven by a position actuator (the servo's P/D loop, force-limited); a
  fixed tendon  spool - r1*proximal - r2*distal  whose upper limit is the cable being taut
  (a one-sided constraint: the cable pulls, never pushes); two passive hinge joints with
  return springs preloaded against their open stops; an FlX pad on the distal link on a stiff
  spring hinge whose deflection is the FSR's input.

  Collision filtering uses contype/conaffinity bits instead of <exclude> pairs: hand geoms have
  contype=1 conaffinity=2, object geoms contype=2 conaffinity=1, so the hand never collides
  with itself (this also covers the palm-link pairs MuJoCo does not filter for a welded palm)
  and the object touches the palm, links and pads.
-->
<mujoco model="hapticpose_hand">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.004" gravity="0 9.81 0" integrator="implicitfast" cone="elliptic" impratio="10">
    <flag energy="disable"/>
  </option>

  <default>
    <geom contype="1" conaffinity="2" condim="3" friction="0.7 0.005 0.0001"
          solref="0.008 1" solimp="0.95 0.99 0.001"/>
    <default class="link">
      <geom type="box" rgba="0.35 0.38 0.42 1" density="1200"/>
      <joint type="hinge" axis="0 0 1" armature="2e-5" damping="0.004"/>
    </default>
    <default class="pad">
      <geom type="box" rgba="0.9 0.55 0.15 1" density="1100" friction="0.7 0.005 0.0001"/>
      <joint type="hinge" axis="0 0 1" stiffness="2.0" springref="0" range="-0.01 0.12"
             armature="1e-4" damping="0.01" frictionloss="0.0015"/>
    </default>
    <default class="spool">
      <joint type="slide" axis="1 0 0" armature="20" damping="0" range="-0.01 0.04"/>
    </default>
  </default>

  <asset>
    <!-- scene:assets -->
  </asset>

  <worldbody>
    <light pos="0 0.1 0.5" dir="0 0 -1"/>
    <body name="palm" pos="0 0.04 0">
      <geom name="palm" type="box" size="0.07 0.008 0.012" pos="0 -0.008 0" rgba="0.2 0.2 0.22 1"/>

      <!-- finger 1 (-x side); joint axis -z so a positive angle flexes toward +x; the pad hinge
           turns the other way: a positive pad angle is the pad pressed outward by a contact -->
      <body name="f1_proximal" pos="-0.045 0 0">
        <joint name="f1_proximal" class="link" axis="0 0 -1" range="-1.0 1.6" stiffness="0.03" springref="-1.05"/>
        <geom name="f1_proximal" class="link" size="0.006 0.04 0.01" pos="0 0.04 0"/>
        <body name="f1_distal" pos="0 0.08 0">
          <joint name="f1_distal" class="link" axis="0 0 -1" range="0 0.8" stiffness="0.2" springref="-0.1"/>
          <geom name="f1_distal" class="link" size="0.006 0.025 0.01" pos="0 0.025 0"/>
          <body name="f1_pad" pos="0.006 0.004 0">
            <joint name="f1_pad" class="pad" axis="0 0 1"/>
            <geom name="f1_pad" class="pad" size="0.002 0.02 0.009" pos="0.002 0.022 0"/>
          </body>
        </body>
      </body>

      <!-- finger 2 (+x side), mirror image -->
      <body name="f2_proximal" pos="0.045 0 0">
        <joint name="f2_proximal" class="link" axis="0 0 1" range="-1.0 1.6" stiffness="0.03" springref="-1.05"/>
        <geom name="f2_proximal" class="link" size="0.006 0.04 0.01" pos="0 0.04 0"/>
        <body name="f2_distal" pos="0 0.08 0">
          <joint name="f2_distal" class="link" axis="0 0 1" range="0 0.8" stiffness="0.2" springref="-0.1"/>
          <geom name="f2_distal" class="link" size="0.006 0.025 0.01" pos="0 0.025 0"/>
          <body name="f2_pad" pos="-0.006 0.004 0">
            <joint name="f2_pad" class="pad" axis="0 0 -1"/>
            <geom name="f2_pad" class="pad" size="0.002 0.02 0.009" pos="-0.002 0.022 0"/>
          </body>
        </body>
      </body>

      <!-- servo spools (kinematically separate; coupled to the fingers only by the tendons) -->
      <body name="f1_spool" pos="-0.02 -0.03 0">
        <joint name="f1_spool" class="spool"/>
        <geom type="sphere" size="0.004" contype="0" conaffinity="0" mass="0.01"/>
      </body>
      <body name="f2_spool" pos="0.02 -0.03 0">
        <joint name="f2_spool" class="spool"/>
        <geom type="sphere" size="0.004" contype="0" conaffinity="0" mass="0.01"/>
      </body>
    </body>
    <!-- scene:object -->
  </worldbody>

  <tendon>
    <!-- length = wound - r1*proximal - r2*distal (r1 10 mm, r2 3.5 mm); taut (limit active) at 0.0035 = r1*0.35 -->
    <fixed name="f1_tendon" limited="true" range="-0.2 0.0035" solreflimit="-900 -60">
      <joint joint="f1_spool" coef="1"/>
      <joint joint="f1_proximal" coef="-0.010"/>
      <joint joint="f1_distal" coef="-0.0035"/>
    </fixed>
    <fixed name="f2_tendon" limited="true" range="-0.2 0.0035" solreflimit="-900 -60">
      <joint joint="f2_spool" coef="1"/>
      <joint joint="f2_proximal" coef="-0.010"/>
      <joint joint="f2_distal" coef="-0.0035"/>
    </fixed>
  </tendon>

  <actuator>
    <!-- servo position loop: 1e5 N/m on the tendon, force limit 250 N (stall torque / spool radius) -->
    <position name="f1_servo" joint="f1_spool" kp="1e5" kv="3000" ctrlrange="-0.01 0.04" forcerange="-250 250"/>
    <position name="f2_servo" joint="f2_spool" kp="1e5" kv="3000" ctrlrange="-0.01 0.04" forcerange="-250 250"/>
  </actuator>
</mujoco>
