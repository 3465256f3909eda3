#!/bin/sh
# Runs inside the test VM at each boot (vmtest.service, from the payload disk that
# scripts/test-vm.sh attaches): installs the car's and the trainer's packages, starts
# fastrlap-trainer@sim and fastrlap@sim.target and checks them under systemd. Every finding is a line "VMTEST ..." on the second serial port
# (ttyS1); the last is "VMTEST END pass" or "VMTEST END fail".
exec >/dev/ttyS1 2>&1
P=/payload
car=sim
units="sensors encoder controller uplink recorder"
phase_file=/var/lib/vmtest/phase

say() { echo "VMTEST $*"; }
now() { cut -d' ' -f1 /proc/uptime; }
since() { echo "$(now) $1" | awk '{ printf "%.1f", $1 - $2 }'; }
finish() {
  say "END $1"
  sync
  systemctl poweroff
  exit 0
}
fail() {
  say "FAIL $*"
  # Where each service sees the bus: its mounts of /tmp and /dev/shm, and what is there.
  for u in $units; do
    pid="$(systemctl show -p MainPID --value "fastrlap-$u@$car.service")"
    [ "$pid" != 0 ] || continue
    echo "VMLOG $u pid $pid: ns $(readlink /proc/"$pid"/ns/mnt /proc/"$pid"/ns/net /proc/"$pid"/ns/ipc | tr '\n' ' ')"
    grep -E ' /tmp| /dev/shm| /dev ' /proc/"$pid"/mountinfo | sed "s/^/VMLOG $u mount: /"
    echo "VMLOG $u sees $(ls /proc/"$pid"/root/tmp/iceoryx2/services 2>&1 | wc -l) service files, $(ls /proc/"$pid"/root/dev/shm 2>&1 | wc -l) in /dev/shm"
  done
  systemctl --no-pager status 'fastrlap-*' 2>&1 | sed 's/^/VMLOG /' | head -100
  journalctl -b --no-pager -n 120 -u 'fastrlap-*' | sed 's/^/VMLOG /'
  finish fail
}
ok() { say "OK $*"; }

# Every unit of the target active, that is, each sent READY=1 (Type=notify). $1: seconds.
uptime_s() { cut -d. -f1 /proc/uptime; }
all_active() {
  end=$(($(uptime_s) + $1))
  while [ "$(uptime_s)" -lt "$end" ]; do
    n=0
    for u in $units; do
      [ "$(systemctl is-active "fastrlap-$u@$car.service")" = active ] && n=$((n + 1))
    done
    [ "$n" = 5 ] && return 0
    sleep 0.2
  done
  return 1
}

# `fastrlap status --json` as the service user: every service alive, and the controller
# answers the frames (its command rate near the sensors' frame rate). $1: seconds.
drives() {
  end=$(($(uptime_s) + $1))
  while [ "$(uptime_s)" -lt "$end" ]; do
    s="$(runuser -u fastrlap -- fastrlap status --car "$car" --json 2>/dev/null)"
    if [ -n "$s" ] && echo "$s" | jq -e '
        .all_alive
        and ([.services[] | select(.service == "sensors") | .rate_hz][0] > 0.7)
        and ([.services[] | select(.service == "controller") | .rate_hz][0]
             >= 0.8 * [.services[] | select(.service == "sensors") | .rate_hz][0])' >/dev/null; then
      echo "$s" | jq -c '[.services[] | {service, alive, rate_hz, status}]' | sed 's/^/VMLOG status: /'
      return 0
    fi
    sleep 1
  done
  echo "$s" | sed 's/^/VMLOG status: /'
  return 1
}

main_pid() { systemctl show -p MainPID --value "fastrlap-$1@$car.service"; }

mkdir -p /var/lib/vmtest
# What the machine is waiting for, every 30 s, should a step hang.
(
  while sleep 30; do
    echo "VMLOG at $(now) s: load $(cut -d' ' -f1-3 /proc/loadavg), jobs: $(systemctl list-jobs --no-legend 2>&1 | tr -s ' ' | tr '\n' ';')"
  done
) &
phase="$(cat "$phase_file" 2>/dev/null || echo 1)"
say "BOOT phase $phase at $(now) s of uptime"

if [ "$phase" = 1 ]; then
  t="$(now)"
  dpkg -i "$P"/fastrlap-car_*_amd64.deb "$P"/fastrlap-trainer_*_amd64.deb >/tmp/dpkg.log 2>&1 ||
    { sed 's/^/VMLOG /' /tmp/dpkg.log; fail "dpkg -i"; }
  ok "dpkg -i of both in $(since "$t") s: $(dpkg-query -W -f '${Package} ${Version} ${Architecture}, ' fastrlap-car fastrlap-trainer)"
  getent passwd fastrlap >/dev/null || fail "systemd-sysusers made no fastrlap user"
  [ -d /tmp/iceoryx2 ] || fail "systemd-tmpfiles made no /tmp/iceoryx2"
  [ "$(stat -c %U:%a /var/lib/fastrlap-trainer/keys)" = fastrlap:700 ] || fail "systemd-tmpfiles made no private keys folder"
  ok "the fastrlap user, /tmp/iceoryx2 and the trainer's keys folder exist"

  # The trainer's side, as on a workstation: the runtime library, its keys, the demo lap
  # and its checkpoints in the car's folder.
  cp "$P/libonnxruntime.so" /usr/local/lib/libonnxruntime.so
  runuser -u fastrlap -- fastrlap-trainer keygen --config /etc/fastrlap/trainer.toml >/tmp/keygen.log 2>&1 ||
    { sed 's/^/VMLOG /' /tmp/keygen.log; fail "fastrlap-trainer keygen as the service user"; }
  install -d -o fastrlap -g fastrlap /var/lib/fastrlap-trainer/$car
  install -o fastrlap -g fastrlap -m 0644 "$P/demo.mcap" "$P/checkpoints.toml" /var/lib/fastrlap-trainer/$car/
  t="$(now)"
  systemctl start "fastrlap-trainer@$car.service" || fail "systemctl start fastrlap-trainer@$car"
  # It encodes the demo lap's frames (emulated: minutes) before it serves.
  end=$(($(uptime_s) + 600))
  until journalctl -b --no-pager -o cat -u "fastrlap-trainer@$car.service" | grep -q "trainer serving"; do
    [ "$(systemctl is-active "fastrlap-trainer@$car.service")" = active ] || fail "the trainer's unit stopped"
    [ "$(uptime_s)" -lt "$end" ] || fail "the trainer did not serve within 600 s"
    sleep 1
  done
  journalctl -b --no-pager -o cat -u "fastrlap-trainer@$car.service" | grep -E "demo buffer|trainer serving" | sed 's/^/VMLOG trainer: /'
  ok "the trainer's unit serves $(since "$t") s after its start (the demo lap encoded in its sandbox)"

  # What a person adds on a car: the trainer's public key, the checkpoints; here, the
  # goal-seeking actor in place of the untrained one.
  cp /var/lib/fastrlap-trainer/keys/actor.pub /etc/fastrlap/actor.pub
  cp "$P/goal-seeking.onnx" /usr/share/fastrlap/models/actor-initial.onnx
  # Under TCG the encoder takes about 0.4 s a frame: this car runs at 1 Hz (the CPU is shared with builds), its features
  # allowed that age.
  sed -i -e 's/^rate_hz = .*/rate_hz = 1.0/' -e 's/^watchdog_ms = .*/watchdog_ms = 2500/' \
    -e 's/^command_timeout_ms = .*/command_timeout_ms = 2500/' /etc/fastrlap/fastrlap.toml
  sed -i 's/^control_hz = .*/control_hz = 1.0/' /etc/fastrlap/sim.toml
  # ...and each loop's watchdog that much slower: 10 s, not 2 to 5 (drop-ins).
  for u in sensors encoder controller uplink recorder; do
    mkdir -p "/etc/systemd/system/fastrlap-$u@.service.d"
    printf '[Service]\nWatchdogSec=10s\n' >"/etc/systemd/system/fastrlap-$u@.service.d/tcg.conf"
  done
  systemctl daemon-reload
  install -d -o fastrlap -g fastrlap /var/lib/fastrlap /var/lib/fastrlap/$car
  install -o fastrlap -g fastrlap -m 0644 "$P/checkpoints.toml" /var/lib/fastrlap/$car/checkpoints.toml

  t="$(now)"
  timeout 300 systemctl start "fastrlap@$car.target" || fail "systemctl start fastrlap@$car.target"
  all_active 120 || fail "not every unit became active"
  ok "every unit active (READY=1) $(since "$t") s after systemctl start"
  drives 60 || fail "the loop does not drive"
  ok "the car drives: every service alive, commands answer frames"

  # Hardened units on one bus: the encoder publishes what the controller reads.
  for u in $units; do
    systemctl show -p ProtectSystem,NoNewPrivileges,PrivateDevices,RestrictAddressFamilies --value \
      "fastrlap-$u@$car.service" | tr '\n' ' ' | sed "s/^/VMLOG $u sandbox: /"
    echo
  done
  ok "the hardened units share the bus"

  # The car's steps reach the trainer's unit (the uplink's and the trainer's sandboxes
  # both open to the network) and are stored there.
  steps=/var/lib/fastrlap-trainer/$car/$car/steps.log
  end=$(($(uptime_s) + 120))
  until [ -s "$steps" ]; do
    [ "$(uptime_s)" -lt "$end" ] || fail "the trainer stored no step of the car within 120 s"
    sleep 1
  done
  sleep 5
  ok "the trainer stores the car's steps: $steps holds $(stat -c %s "$steps") bytes"

  pid="$(main_pid encoder)"
  restarts="$(systemctl show -p NRestarts --value "fastrlap-encoder@$car.service")"
  t="$(now)"
  kill -STOP "$pid"
  end=$(($(uptime_s) + 60))
  while [ "$(main_pid encoder)" = "$pid" ] || [ "$(systemctl is-active "fastrlap-encoder@$car.service")" != active ]; do
    sleep 0.2
    [ "$(uptime_s)" -lt "$end" ] || fail "the stopped encoder (pid $pid) was not restarted within 60 s"
  done
  ok "kill -STOP of the encoder (pid $pid): restarted as pid $(main_pid encoder) and active $(since "$t") s later (WatchdogSec=10s here, RestartSec=1s; restarts $restarts -> $(systemctl show -p NRestarts --value "fastrlap-encoder@$car.service"))"
  journalctl -b --no-pager -u "fastrlap-encoder@$car.service" | grep -i watchdog | sed 's/^/VMLOG /'
  drives 60 || fail "the loop does not drive after the encoder's restart"
  ok "the loop drives again"

  lines="$(journalctl -b --no-pager -o cat "_SYSTEMD_UNIT=fastrlap-encoder@$car.service" | wc -l)"
  [ "$lines" -gt 0 ] || fail "journalctl holds no line of the encoder itself"
  journalctl -b --no-pager -o cat "_SYSTEMD_UNIT=fastrlap-encoder@$car.service" | head -3 | sed 's/^/VMLOG encoder: /'
  ok "journalctl -u fastrlap-encoder@$car holds $lines lines of the service's own"

  systemctl enable "fastrlap@$car.target" >/dev/null 2>&1 || fail "systemctl enable"
  echo 2 >"$phase_file"
  sync
  say "REBOOT"
  systemctl reboot
  exit 0
fi

t="$(now)"
all_active 180 || fail "after the reboot, the enabled target did not come back"
ok "after the reboot every unit came back by itself (active $(now) s after boot)"
drives 60 || fail "the loop does not drive after the reboot"
ok "the car drives after the reboot"

# The camera against a kernel device: vivid, the virtual video test driver, one capture
# node with one webcam input. `fastrlap car camera --seconds` reads it as the sensors
# service does (the real ioctls, mmap'ed buffers, the newest frame, monotonic stamps).
vivid() { modprobe vivid n_devs=1 node_types=0x1 num_inputs=1 input_types=0x0 && udevadm settle; }
vivid || fail "modprobe vivid"
[ -c /dev/video0 ] || fail "vivid made no /dev/video0"
v4l2-ctl -d /dev/video0 --info 2>&1 | grep -E 'Driver name|Card type' | sed 's/^/VMLOG vivid: /'
camera_config() { # $1 format, $2 width, $3 height
  printf '[cars.cam]\nbackend = "car"\n[cars.cam.vesc]\nport = "/dev/ttyACM0"\n[cars.cam.camera]\n%s\nwidth = %s\nheight = %s\nfps = 30.0\n' \
    "$1" "$2" "$3" >/tmp/camera.toml
}
read_camera() { # $1 seconds; the JSON report in /tmp/watch.json
  fastrlap car camera --config /tmp/camera.toml --car cam --seconds "$1" --json --out /tmp/frame.png \
    >/tmp/watch.json 2>/tmp/watch.log
}
camera_config 'device = "/dev/video0"
format = "yuyv"' 640 480
read_camera 5 || { sed 's/^/VMLOG /' /tmp/watch.log; fail "V4L2 capture from vivid in YUYV"; }
echo "VMLOG yuyv: $(cat /tmp/watch.json)"
jq -e '.frames >= 25 and .fps > 10 and .fps < 33 and .age_p50_ms < 200 and .faults == 0' /tmp/watch.json >/dev/null ||
  fail "vivid's YUYV frames: $(cat /tmp/watch.json)"
ok "V4L2 from vivid, YUYV 640x480 asked at 30/s: $(jq -r '"\(.frames) frames, \(.fps | . * 10 | round / 10) frames/s, \(.age_p50_ms | . * 10 | round / 10) ms old when read (median), \(.age_max_ms | round) ms at most"' /tmp/watch.json)"
# Capture to bus, as `fastrlap bench camera` prints it (docs/results.md).
fastrlap bench camera --config /tmp/camera.toml --car cam --seconds 10 --json >/tmp/bench.json 2>/tmp/bench.log ||
  { sed 's/^/VMLOG /' /tmp/bench.log; fail "fastrlap bench camera on vivid"; }
ok "bench camera on vivid: $(jq -c '{frames, camera_fps, capture_to_bus_p50_ms, capture_to_bus_p99_ms, capture_to_bus_max_ms, frame_p50_ms}' /tmp/bench.json)"
camera_config 'device = "/dev/video0"
format = "bgrx"' 640 480
if read_camera 3 && jq -e '.frames > 5' /tmp/watch.json >/dev/null; then
  ok "V4L2 from vivid, BGRx (XR24): $(jq -c '{frames, fps}' /tmp/watch.json)"
else
  say "NOTE vivid BGRx (XR24): $(tail -1 /tmp/watch.log)"
fi

# Unplugged while capturing: vivid's disconnect control unregisters the device (rmmod
# cannot while a reader holds it open); the camera faults and closes, the module is loaded
# again, and the camera opens again by itself.
camera_config 'device = "/dev/video0"
format = "yuyv"' 640 480
read_camera 14 &
reader=$!
sleep 4
v4l2-ctl -d /dev/video0 -c disconnect=1 || fail "vivid's disconnect control"
t="$(now)"
end=$(($(uptime_s) + 10))
until rmmod vivid 2>/dev/null; do
  [ "$(uptime_s)" -lt "$end" ] || fail "vivid stayed in use after the disconnect (the camera kept it open)"
  sleep 0.2
done
ok "vivid disconnected and unloaded $(since "$t") s later (the camera closed it)"
sleep 1
vivid || fail "modprobe vivid again"
wait "$reader" || { sed 's/^/VMLOG /' /tmp/watch.log; fail "car camera through the unplug"; }
echo "VMLOG unplug: $(cat /tmp/watch.json)"
jq -e '.faults >= 1 and .recoveries >= 1' /tmp/watch.json >/dev/null ||
  fail "the camera did not fault and come back: $(cat /tmp/watch.json)"
ok "unplug while capturing: $(jq -r '"\(.faults) fault(s) (\(.last_error)), \(.recoveries) recovery, \(.frames) frames in all"' /tmp/watch.json)"

# The GStreamer source on the same device: v4l2src (the plugin from the payload), YUY2
# converted to BGRx.
export GST_PLUGIN_PATH="$P/gst-plugins"
camera_config 'source = "gstreamer"
pipeline = "v4l2src device=/dev/video0 ! video/x-raw,format=YUY2,width=640,height=480 ! videoconvert ! video/x-raw,format=BGRx ! appsink"' 640 480
read_camera 5 || { sed 's/^/VMLOG /' /tmp/watch.log; fail "GStreamer's v4l2src on vivid"; }
jq -e '.frames >= 25 and .faults == 0' /tmp/watch.json >/dev/null || fail "v4l2src frames: $(cat /tmp/watch.json)"
ok "GStreamer v4l2src on vivid: $(jq -c '{frames, fps, age_p50_ms, age_max_ms}' /tmp/watch.json)"
fastrlap bench camera --config /tmp/camera.toml --car cam --seconds 10 --json >/tmp/bench.json 2>/tmp/bench.log ||
  { sed 's/^/VMLOG /' /tmp/bench.log; fail "fastrlap bench camera on v4l2src"; }
ok "bench camera on v4l2src (vivid): $(jq -c '{frames, camera_fps, capture_to_bus_p50_ms, capture_to_bus_p99_ms, capture_to_bus_max_ms, frame_p50_ms}' /tmp/bench.json)"

# The GStreamer source of the package, on GStreamer's test pattern.
camera_config 'source = "gstreamer"
pipeline = "test"' 320 240
read_camera 4 || { sed 's/^/VMLOG /' /tmp/watch.log; fail "the GStreamer test pattern"; }
jq -e '.frames >= 20 and .faults == 0' /tmp/watch.json >/dev/null || fail "GStreamer frames: $(cat /tmp/watch.json)"
ok "GStreamer test pattern in the package: $(jq -c '{frames, fps, age_p50_ms}' /tmp/watch.json)"
finish pass
