#!/usr/bin/env bash
# The packages under a real systemd: boots Debian bookworm in a VM (qemu, systemd as PID 1),
# installs the amd64 fastrlap-car and fastrlap-trainer packages with dpkg -i and runs
# tests/vm/guest.sh there: the trainer's unit for car sim with a demo lap made here, then
# fastrlap@sim.target with a goal-seeking actor on the simulator, every unit READY, the loop
# driving, its steps stored by the trainer, the watchdog restarting a stopped encoder, the
# journal, `fastrlap status` as the service user, and the enabled target back after a reboot;
# then the camera: V4L2 capture from vivid (the kernel's virtual video driver) through a
# disconnect and the module loaded again, GStreamer's v4l2src on vivid, and the GStreamer test
# pattern.
#   scripts/test-vm.sh [--deb FILE] [--trainer-deb FILE]
#                      default: builds them (scripts/build-car.sh and build-trainer.sh, --profile ci)
# The VM's image is built once per machine and version (debootstrap, a few minutes) and kept
# in ${FASTRLAP_VM_CACHE:-~/.cache/fastrlap/vm}/v3. The guest runs under TCG (software emulation);
# FASTRLAP_VM_KVM=1 uses KVM where a guest boots with it. Needs root (debootstrap), and
# installs debootstrap, qemu-system-x86, qemu-utils and e2fsprogs with apt-get when missing.
set -euo pipefail
cd "$(dirname "$0")/.."

deb=
trainer_deb=
while [ $# -gt 0 ]; do
  case "$1" in
    --deb) deb="$2"; shift 2 ;;
    --trainer-deb) trainer_deb="$2"; shift 2 ;;
    -h|--help) sed -n '2,13p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "test-vm: unknown argument $1" >&2; exit 2 ;;
  esac
done

need=()
command -v debootstrap >/dev/null 2>&1 || need+=(debootstrap)
command -v qemu-system-x86_64 >/dev/null 2>&1 || need+=(qemu-system-x86)
command -v mkfs.ext4 >/dev/null 2>&1 || need+=(e2fsprogs)
command -v qemu-img >/dev/null 2>&1 || need+=(qemu-utils)
if [ ${#need[@]} -gt 0 ]; then
  [ "$(id -u)" = 0 ] || { echo "test-vm: needs ${need[*]} (sudo apt-get install ${need[*]})" >&2; exit 1; }
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
fi

scripts/setup.sh
if [ -z "$deb" ]; then
  scripts/build-car.sh --profile ci
  deb="$(ls -t target/debian/fastrlap-car_*_amd64.deb | head -1)"
fi
if [ -z "$trainer_deb" ]; then
  scripts/build-trainer.sh --profile ci
  trainer_deb="$(ls -t target/debian/fastrlap-trainer_*_amd64.deb | head -1)"
fi
for f in "$deb" "$trainer_deb"; do
  [ -f "$f" ] || { echo "test-vm: no package at $f" >&2; exit 1; }
done

# v3: GStreamer's libraries (the car's package links them), its base plugins (the test
# pattern) and what v4l2src links, and v4l-utils (vivid's controls).
cache="${FASTRLAP_VM_CACHE:-$HOME/.cache/fastrlap/vm}/v3"
base="$cache/bookworm.img"
if [ ! -f "$base" ]; then
  [ "$(id -u)" = 0 ] || { echo "test-vm: building the VM image needs root (debootstrap)" >&2; exit 1; }
  echo "test-vm: building the VM image in $cache (once per machine)" >&2
  mkdir -p "$cache"
  root="$cache/root.partial"
  rm -rf "$root"
  debootstrap --variant=minbase \
    --include=systemd-sysv,linux-image-amd64,udev,kmod,jq,libgstreamer1.0-0,libgstreamer-plugins-base1.0-0,gstreamer1.0-plugins-base,libgudev-1.0-0,v4l-utils \
    bookworm "$root" http://deb.debian.org/debian >"$cache/debootstrap.log" 2>&1 ||
    { tail -20 "$cache/debootstrap.log" >&2; exit 1; }
  echo fastrlap-vm >"$root/etc/hostname"
  echo "/dev/vda / ext4 rw,errors=remount-ro 0 1" >"$root/etc/fstab"
  # The test's runner: at each boot, tests/vm/guest.sh from the payload disk.
  cat >"$root/etc/systemd/system/vmtest.service" <<'UNIT'
[Unit]
Description=fastrlap VM test (tests/vm/guest.sh from the payload disk)
ConditionPathExists=/dev/vdb
After=systemd-user-sessions.service

[Service]
Type=simple
ExecStart=/bin/sh -c 'mkdir -p /payload && mount -o ro /dev/vdb /payload && exec /bin/sh /payload/guest.sh'

[Install]
WantedBy=multi-user.target
UNIT
  ln -sf /etc/systemd/system/vmtest.service "$root/etc/systemd/system/multi-user.target.wants/vmtest.service"
  cp "$root"/boot/vmlinuz-* "$cache/vmlinuz"
  cp "$root"/boot/initrd.img-* "$cache/initrd.img"
  mkfs.ext4 -q -F -d "$root" "$cache/bookworm.img.partial" 1500M
  mv "$cache/bookworm.img.partial" "$base"
  rm -rf "$root"
fi

run="$(mktemp -d)"
trap 'rm -rf "$run"' EXIT
payload="$run/payload"
mkdir -p "$payload"
cp "$deb" "$trainer_deb" "$payload/"
cp tests/vm/guest.sh "$payload/guest.sh"
# GStreamer's v4l2src, from this machine's gstreamer1.0-plugins-good (scripts/setup.sh): the
# package itself does not install in a debootstrap image (its dconf-service needs a dbus).
mkdir -p "$payload/gst-plugins"
cp "$(pkg-config --variable=pluginsdir gstreamer-1.0)/libgstvideo4linux2.so" "$payload/gst-plugins/"
cp .ort/libonnxruntime.so.1.31.1 "$payload/libonnxruntime.so"
target/ci/fastrlap model goal-seeking-actor --out "$payload/goal-seeking.onnx" >/dev/null
# The trainer's demo lap, driven here (the VM's emulated CPU would take many minutes).
echo "test-vm: recording the demo lap on outdoor-d for the VM's trainer" >&2
target/ci/fastrlap demo --track tracks/outdoor-d.toml --out "$run/demo" >"$run/demo.log" 2>&1 ||
  { tail -20 "$run/demo.log" >&2; exit 1; }
cp "$run/demo/demo.mcap" "$payload/demo.mcap"
# outdoor-d's checkpoints (tests/src/lib.rs, OUTDOOR_D_CHECKPOINTS).
cat >"$payload/checkpoints.toml" <<'TOML'
format = 1
source = "scripts/test-vm.sh"
points = [[0.0, 0.0], [9.7, 1.9], [16.4, 8.8], [10.4, 15.7], [0.8, 14.1], [-5.7, 7.0]]
TOML
mkfs.ext4 -q -F -d "$payload" "$run/payload.img" 256M
qemu-img create -q -f qcow2 -F raw -b "$base" "$run/disk.qcow2"

accel=(-accel tcg)
[ "${FASTRLAP_VM_KVM:-0}" = 1 ] && accel=(-accel kvm -cpu host)
echo "test-vm: booting the VM (its findings in $run/findings.log while it runs)" >&2
start=$(date +%s)
status=0
# ttyS0: the kernel's and systemd's console; ttyS1: the guest's findings alone (a getty on
# the console would hang up its other writers).
timeout 1500 qemu-system-x86_64 "${accel[@]}" -m 1536 -smp 2 -display none -monitor none -nic none \
  -serial "file:$run/console.log" -serial "file:$run/findings.log" \
  -kernel "$cache/vmlinuz" -initrd "$cache/initrd.img" \
  -append "console=ttyS0 root=/dev/vda rw quiet" \
  -drive "file=$run/disk.qcow2,format=qcow2,if=virtio" \
  -drive "file=$run/payload.img,format=raw,if=virtio,readonly=on" \
  </dev/null >"$run/qemu.log" 2>&1 || status=$?
elapsed=$(( $(date +%s) - start ))
mkdir -p target/test-vm
cp "$run/console.log" "$run/findings.log" target/test-vm/
tr -d '\r' <"$run/findings.log"
[ -s "$run/qemu.log" ] && cat "$run/qemu.log" >&2
if [ "$status" = 124 ]; then
  echo "test-vm: the VM did not finish within 1500 s (target/test-vm/: findings.log, console.log)" >&2
  exit 1
fi
if grep -aq '^VMTEST END pass' "$run/findings.log"; then
  echo "test-vm: passed in $elapsed s, two boots (target/test-vm/: findings.log, console.log)" >&2
else
  echo "test-vm: FAILED after $elapsed s (target/test-vm/: findings.log, console.log)" >&2
  exit 1
fi
