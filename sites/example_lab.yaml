# Example site: a motion-capture lab with a ground PC, a Vicon system and two VOXL2 quadrotors.
#
# A site file holds what differs from one lab to the next; missions (missions/*.yaml) stay the same everywhere.
# Copy this file, replace each value by your lab's as described next to it, then check every vehicle with
#   flightstack preflight --site sites/my_lab.yaml --vehicle 0 --mission missions/two_swap.yaml
# Relative paths (the key folder) start from this file's folder. Units: SI (s, m, Hz, rad).

name: example_lab

ground:
  # IPv4 address of the ground PC on the lab network (fixed lease). It runs `flightstack mocap-relay` (the relay
  # sends from this address) and QGroundControl. Find it with `ip -4 addr` on the ground PC.
  address: 192.168.10.2
  # Who starts a team mission once every vehicle hovers at its start: operator (the vehicles wait for the team start
  # that `flightstack fleet` sends, key s) or auto (they start by themselves when all are ready; the default).
  # A vehicle flying alone always starts by itself.
  start: operator

mocap:
  # How the companions get their pose. relay: the ground PC reads the mocap system and sends each vehicle its own
  # pose as MAVLink ATT_POS_MOCAP over UDP (one connection to the mocap server for the whole team, works over
  # Wi-Fi). vicon / optitrack / qualisys / vrpn: every companion connects to the mocap server itself.
  kind: relay
  # What the relay reads: vicon, optitrack, qualisys or vrpn (through the motioncapture library), mock (a fixed
  # test pose), or external when another program already sends ATT_POS_MOCAP to the companions.
  system: vicon
  # The mocap server's address (Vicon Tracker / Motive / QTM PC, or the VRPN server).
  host: 192.168.10.3
  # The mocap world's vertical axis: z (Vicon, Qualisys, VRPN default) or y (OptiTrack Motive's default).
  # The relay converts a Y-up world to the stack's Z-up ENU frame; x must point along the lab's "east".
  up_axis: z
  # Capture-to-delivery latency of the mocap system itself, s (Vicon Tracker shows it; ~3-5 ms). The relay stamps
  # each pose with its arrival time minus this value, because motioncapture reports no frame timestamps.
  latency_s: 0.004
  # Frame rate the mocap system is set to, Hz (the preflight wants at least preflight.mocap_min_rate_hz per body).
  rate_hz: 100
  # Extra motioncapture.connect options as text, e.g. {port: "22223"} for Qualisys; usually empty.
  options: {}

clock:
  # Largest accepted offset between a companion's clock and the ground PC's (which stamps the relayed poses), s.
  # The neighbour channel and the estimator compare timestamps across machines, so synchronize every companion
  # to the ground PC with chrony (ground PC as the NTP server; check with `chronyc tracking`).
  # The preflight measures the offset as the 5th percentile of (arrival time - capture stamp) of the relayed
  # poses minus expected_latency_s.
  max_offset_s: 0.005
  # Capture-to-arrival delay of a relayed pose when the clocks agree, s: mocap latency_s plus the relay and the
  # network (Wi-Fi adds 1-3 ms). Measure it once with synchronized clocks (`flightstack preflight --json`).
  expected_latency_s: 0.006

neighbours:
  # Signed neighbour channel between the companions: mcast (one IPv4 multicast group, joined on each companion's
  # address) or peers (unicast to every other companion of the mission, where the access point drops multicast).
  transport: mcast
  # Multicast group (transport mcast): any 239.x.y.z address nothing else in the lab uses.
  group: 239.255.145.51
  # UDP port of the channel (with peers, a vehicle's neighbour_port overrides it).
  port: 14700
  # The folder of the team's keyrings: v<id>.keys for each vehicle, console.keys for the ground PC (mode 600). Make
  # them with `flightstack keys make --site sites/example_lab.yaml` and copy each vehicle's file, and only that one,
  # to its companion's folder of the same name. A companion's keyring lets it speak as itself only.
  key_dir: keys

vehicles:
  # One entry per quadrotor. id: its mission id; its PX4 MAV_SYS_ID must be id + 1.
  - id: 0
    # Rigid-body name of the vehicle in the mocap software (case-sensitive).
    body: quad0
    # IPv4 address of the vehicle's companion computer on the lab network (fixed lease); the relay sends its pose
    # there and the neighbour channel uses it.
    companion: 192.168.10.20
    # The companion's MAVLink connection to PX4 (pymavlink connection string). On a VOXL2, voxl-mavlink-server
    # listens for heartbeats on UDP 14550 and opens a link to each new sender, forwarding all autopilot traffic both
    # ways, so a process on the VOXL2 connects with udpout:127.0.0.1:14550 (check the ports in
    # /etc/modalai/voxl-mavlink-server.conf and with voxl-inspect-mavlink). A companion wired to a PX4 TELEM port
    # uses the serial device and baud rate instead, e.g. /dev/ttyS1,921600 (PX4: MAV_1_CONFIG = TELEM 2,
    # MAV_1_MODE = Onboard, SER_TEL2_BAUD = 921600). PX4 SITL: udpin:0.0.0.0:14540.
    px4: udpout:127.0.0.1:14550
    # UDP port the companion receives its relayed pose on (the relay sends to companion:mocap_port).
    mocap_port: 14640
  # Vehicle 1: a companion wired to the flight controller's TELEM2 port (serial link to PX4).
  - id: 1
    body: quad1
    companion: 192.168.10.21
    px4: /dev/ttyS1,921600
    mocap_port: 14640

preflight:
  # Thresholds of `flightstack preflight`; the defaults suit most labs.
  # How long the links are watched, s (vision is sent to PX4 and neighbour probes exchanged meanwhile).
  duration_s: 3.0
  # Largest accepted PX4 COM_OF_LOSS_T, s: how long PX4 waits for setpoints before its offboard-loss failsafe.
  offboard_loss_max_s: 1.0
  # Accepted PX4 COM_OBL_RC_ACT actions when offboard setpoints stop: land (4) or hold (5) in a mocap lab.
  offboard_loss_actions: [land, hold]
  # Whether EKF2_EV_CTRL must also fuse the vision yaw (bit 3; recommended indoors where the compass is unreliable).
  require_vision_yaw: false
  # Lowest accepted pose rate of the vehicle's rigid body, Hz (EKF2 needs 30-50 Hz of vision).
  mocap_min_rate_hz: 50
  # Largest accepted median capture-to-arrival delay of a relayed pose, s.
  mocap_max_latency_s: 0.03
  # Largest tilt of the vehicle standing on the floor, rad (0.26 = 15 deg); more means a wrong up axis or a rigid
  # body defined with the vehicle tilted.
  max_tilt_rad: 0.26
  # Largest accepted median distance between PX4's local position and the mocap position, m.
  vision_max_error_m: 0.05
  # Largest accepted p99 NMPC step time as a fraction of the control period (the rest is for I/O and estimation).
  cpu_max_fraction: 0.5
  # NMPC steps timed by the CPU check, and neighbours placed in range around the vehicle meanwhile.
  cpu_steps: 300
  cpu_neighbours: 3
