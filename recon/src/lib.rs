//! fastrlap-recon: converts RECON (Shah et al., "Rapid Exploration for Open-World
//! Navigation") into the prior dataset layout (`fastrlap_core::dataset`), so the encoder can
//! be pre-trained on the data the paper used. RECON is one HDF5 file per trajectory of a
//! Clearpath Jackal:
//!
//! - `images/rgb_left`: one JPEG per step (variable-length byte arrays or fixed-length byte
//!   strings);
//! - `jackal/position` [T, 3] (m, odometry frame), `jackal/yaw` [T] (rad),
//!   `jackal/linear_velocity` [T] (m/s), `jackal/angular_velocity` [T] (rad/s);
//! - `commands/linear_velocity` [T], `commands/angular_velocity` [T];
//! - optional: `imu/linear_acceleration` [T, 3], `collision/any` [T] (0/1).
//!
//! Each file becomes one drive: frames resized to 128x128, the state from the odometry, the
//! command of each step, and steps with `collision/any` marked as recovering (the reward's
//! stuck penalty), as the simulator's explorer marks its back-offs.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use fastrlap_core::dataset::{
    DriveInfo, FORMAT, MODE_EXPLORE, MODE_RECOVER, Manifest, VehicleInfo,
};
use fastrlap_core::recording::McapLog;
use fastrlap_core::recording::{CommandRecord, StateRecord};
use hdf5::types::{TypeDescriptor, VarLenArray};
use hdf5_metno as hdf5;

/// Side of the frames written (the encoder's input).
pub const SIZE: usize = fastrlap_camera::SIZE;
/// The vehicle's name in the converted files.
pub const JACKAL: &str = "jackal";

/// What to convert (the arguments of `fastrlap-import-recon`).
#[derive(Debug, Clone, clap::Args)]
pub struct ImportOptions {
    /// An .hdf5 file, or a folder searched for them (e.g. recon_release/).
    #[arg(long)]
    pub input: PathBuf,
    /// Folder to create (it must not hold a dataset already).
    #[arg(long)]
    pub out: PathBuf,
    /// Steps per second of the files (they hold no clock of their own).
    #[arg(long, default_value_t = 5.0)]
    pub rate_hz: f64,
    /// The Jackal's top speed, m/s (scales the commanded speed to an action in [-1, 1]).
    #[arg(long, default_value_t = 2.0)]
    pub max_speed: f64,
    /// The Jackal's top yaw rate, rad/s.
    #[arg(long, default_value_t = 2.0)]
    pub max_yaw_rate: f64,
    /// Camera height above the ground, m (recorded in dataset.json).
    #[arg(long, default_value_t = 0.35)]
    pub camera_height: f64,
}

/// One trajectory read from HDF5.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    /// RGB frames, SIZE x SIZE each.
    pub frames: Vec<Vec<u8>>,
    pub position: Vec<[f64; 3]>,
    pub yaw: Vec<f64>,
    pub linear_velocity: Vec<f64>,
    pub angular_velocity: Vec<f64>,
    pub command_linear: Vec<f64>,
    pub command_angular: Vec<f64>,
    pub accel: Option<Vec<[f64; 3]>>,
    pub collision: Option<Vec<bool>>,
}

fn dataset(file: &hdf5::File, path: &Path, name: &str) -> Result<hdf5::Dataset> {
    file.dataset(name).with_context(|| {
        format!(
            "{}: no dataset `{name}` (not RECON's layout)",
            path.display()
        )
    })
}

fn floats(file: &hdf5::File, path: &Path, name: &str, per_step: usize) -> Result<Vec<f64>> {
    let ds = dataset(file, path, name)?;
    let shape = ds.shape();
    let ok = match per_step {
        1 => shape.len() == 1 || (shape.len() == 2 && shape[1] == 1),
        k => shape.len() == 2 && shape[1] == k,
    };
    if !ok {
        bail!(
            "{}: `{name}` has shape {shape:?}, expected [T{}]",
            path.display(),
            if per_step == 1 {
                String::new()
            } else {
                format!(", {per_step}")
            }
        );
    }
    ds.read_raw::<f64>()
        .with_context(|| format!("{}: `{name}` is not numeric", path.display()))
}

/// The encoded images of `name`, whichever way the bytes are stored.
fn byte_strings(file: &hdf5::File, path: &Path, name: &str) -> Result<Vec<Vec<u8>>> {
    let ds = dataset(file, path, name)?;
    let what = || format!("{}: `{name}`", path.display());
    let descriptor = ds
        .dtype()
        .and_then(|t| t.to_descriptor())
        .with_context(what)?;
    match descriptor {
        TypeDescriptor::VarLenArray(inner)
            if matches!(
                *inner,
                TypeDescriptor::Unsigned(_) | TypeDescriptor::Integer(_)
            ) =>
        {
            let v = ds.read_raw::<VarLenArray<u8>>().with_context(what)?;
            Ok(v.iter().map(|a| a.as_slice().to_vec()).collect())
        }
        TypeDescriptor::FixedAscii(n) | TypeDescriptor::FixedUnicode(n) => {
            let count = ds.size();
            let mut buf = vec![0u8; count * n];
            let dtype = ds.dtype().with_context(what)?;
            // The file's own string type as the memory type: HDF5 copies the bytes as they
            // are (no conversion for a fixed length of unknown size at compile time).
            // SAFETY: `buf` holds count x n bytes, what H5Dread writes for this memory type.
            #[allow(unsafe_code)]
            let status = hdf5::sync::sync(|| unsafe {
                hdf5_metno_sys::h5d::H5Dread(
                    ds.id(),
                    dtype.id(),
                    hdf5_metno_sys::h5s::H5S_ALL,
                    hdf5_metno_sys::h5s::H5S_ALL,
                    hdf5_metno_sys::h5p::H5P_DEFAULT,
                    buf.as_mut_ptr().cast(),
                )
            });
            if status < 0 {
                bail!("{}: cannot read its bytes", what());
            }
            // numpy pads fixed-length byte strings with zeros; a JPEG ends in FF D9.
            Ok(buf
                .chunks_exact(n)
                .map(|c| {
                    let end = c.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
                    c[..end].to_vec()
                })
                .collect())
        }
        other => bail!(
            "{}: holds {other}, expected encoded images (byte strings)",
            what()
        ),
    }
}

/// Decodes a JPEG and scales the whole image to SIZE x SIZE RGB (area-averaged), as the
/// car's camera frames are.
pub fn decode_frame(jpeg: &[u8]) -> Result<Vec<u8>> {
    let (rgb, w, h) = fastrlap_camera::decode_jpeg(jpeg, None)?;
    let mut out = vec![0u8; SIZE * SIZE * 3];
    fastrlap_camera::scale(&rgb, w, fastrlap_camera::Crop::whole(w, h), &mut out);
    Ok(out)
}

/// Reads one RECON file.
pub fn read_trajectory(path: &Path) -> Result<Trajectory> {
    let file = hdf5::File::open(path)
        .with_context(|| format!("cannot open {} as HDF5", path.display()))?;
    let images = byte_strings(&file, path, "images/rgb_left")?;
    let t = images.len();
    let position: Vec<[f64; 3]> = floats(&file, path, "jackal/position", 3)?
        .chunks_exact(3)
        .map(|c| [c[0], c[1], c[2]])
        .collect();
    let yaw = floats(&file, path, "jackal/yaw", 1)?;
    let linear_velocity = floats(&file, path, "jackal/linear_velocity", 1)?;
    let angular_velocity = floats(&file, path, "jackal/angular_velocity", 1)?;
    let command_linear = floats(&file, path, "commands/linear_velocity", 1)?;
    let command_angular = floats(&file, path, "commands/angular_velocity", 1)?;
    let accel = match file.dataset("imu/linear_acceleration") {
        Ok(_) => Some(
            floats(&file, path, "imu/linear_acceleration", 3)?
                .chunks_exact(3)
                .map(|c| [c[0], c[1], c[2]])
                .collect::<Vec<_>>(),
        ),
        Err(_) => None,
    };
    let collision = match file.dataset("collision/any") {
        Ok(_) => Some(
            floats(&file, path, "collision/any", 1)?
                .iter()
                .map(|&c| c != 0.0)
                .collect::<Vec<_>>(),
        ),
        Err(_) => None,
    };
    let lens = [
        ("jackal/position", position.len()),
        ("jackal/yaw", yaw.len()),
        ("jackal/linear_velocity", linear_velocity.len()),
        ("jackal/angular_velocity", angular_velocity.len()),
        ("commands/linear_velocity", command_linear.len()),
        ("commands/angular_velocity", command_angular.len()),
        (
            "imu/linear_acceleration",
            accel.as_ref().map_or(t, Vec::len),
        ),
        ("collision/any", collision.as_ref().map_or(t, Vec::len)),
    ];
    if let Some((name, n)) = lens.iter().find(|(_, n)| *n != t) {
        bail!(
            "{}: `{name}` has {n} steps but images/rgb_left has {t}",
            path.display()
        );
    }
    let frames = images
        .iter()
        .enumerate()
        .map(|(i, j)| decode_frame(j).with_context(|| format!("{}: image {i}", path.display())))
        .collect::<Result<Vec<_>>>()?;
    Ok(Trajectory {
        frames,
        position,
        yaw,
        linear_velocity,
        angular_velocity,
        command_linear,
        command_angular,
        accel,
        collision,
    })
}

/// Writes one trajectory as a drive; returns its collisions (steps that start one).
fn write_drive(traj: &Trajectory, path: &Path, rate_hz: f64) -> Result<u32> {
    let log = McapLog::create(path, JACKAL)?;
    let step_ns = (1e9 / rate_hz).round() as u64;
    let origin = traj.position.first().copied().unwrap_or_default();
    let yaw0 = traj.yaw.first().copied().unwrap_or_default();
    let (s0, c0) = yaw0.sin_cos();
    let mut collisions = 0;
    let mut was_colliding = false;
    for i in 0..traj.frames.len() {
        let t = i as u64 * step_ns;
        let [x, y, _] = traj.position[i];
        let (dx, dy) = (x - origin[0], y - origin[1]);
        // Poses in the frame of the first one, as the car's odometry starts at its start.
        let pose = [
            (c0 * dx + s0 * dy) as f32,
            (-s0 * dx + c0 * dy) as f32,
            wrap(traj.yaw[i] - yaw0) as f32,
        ];
        let accel = traj
            .accel
            .as_ref()
            .map_or([0.0, 0.0, 9.81], |a| a[i].map(|v| v as f32));
        let colliding = traj.collision.as_ref().is_some_and(|c| c[i]);
        if colliding && !was_colliding {
            collisions += 1;
        }
        was_colliding = colliding;
        log.state(StateRecord {
            seq: i as u64,
            capture_ns: t,
            instance: 0,
            sensor_time_s: i as f64 / rate_hz,
            accel,
            accel_peak_horizontal: accel[0].hypot(accel[1]),
            gyro: [0.0, 0.0, traj.angular_velocity[i] as f32],
            velocity: [traj.linear_velocity[i] as f32, 0.0, 0.0],
            pose,
            wheel_speed: traj.linear_velocity[i] as f32,
            estop: false,
        });
        log.camera(t, SIZE as u32, SIZE as u32, &traj.frames[i]);
        log.command(CommandRecord {
            seq: i as u64,
            capture_ns: t,
            answers_seq: i as u64,
            answers_capture_ns: t,
            speed: traj.command_linear[i] as f32,
            steering: traj.command_angular[i] as f32,
            mode: if colliding {
                MODE_RECOVER
            } else {
                MODE_EXPLORE
            }
            .to_string(),
        });
    }
    log.close()?;
    Ok(collisions)
}

fn wrap(a: f64) -> f64 {
    let tau = std::f64::consts::TAU;
    (a + std::f64::consts::PI).rem_euclid(tau) - std::f64::consts::PI
}

/// The .hdf5 files under `input` (or `input` itself), sorted.
pub fn find_files(input: &Path) -> Result<Vec<PathBuf>> {
    if input.is_file() {
        return Ok(vec![input.to_path_buf()]);
    }
    let mut files = Vec::new();
    let mut dirs = vec![input.to_path_buf()];
    while let Some(dir) = dirs.pop() {
        let entries =
            std::fs::read_dir(&dir).with_context(|| format!("cannot read {}", dir.display()))?;
        for e in entries {
            let p = e?.path();
            if p.is_dir() {
                dirs.push(p);
            } else if p.extension().is_some_and(|x| x == "hdf5" || x == "h5") {
                files.push(p);
            }
        }
    }
    files.sort();
    if files.is_empty() {
        bail!("no .hdf5 files in {}", input.display());
    }
    Ok(files)
}

/// Converts every file; `progress(done, total)` after each.
pub fn import(opts: &ImportOptions, mut progress: impl FnMut(usize, usize)) -> Result<Manifest> {
    if [opts.rate_hz, opts.max_speed, opts.max_yaw_rate]
        .iter()
        .any(|v| v.is_nan() || *v <= 0.0)
    {
        bail!("--rate-hz, --max-speed and --max-yaw-rate must be positive");
    }
    let files = find_files(&opts.input)?;
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("cannot create {}", opts.out.display()))?;
    if opts.out.join(fastrlap_core::dataset::MANIFEST).exists() {
        bail!(
            "{} already holds a dataset; choose another --out or remove it",
            opts.out.display()
        );
    }
    let mut drives = Vec::new();
    for (k, file) in files.iter().enumerate() {
        let traj = read_trajectory(file)?;
        let name = format!("drive-{k:05}.mcap");
        let collisions = write_drive(&traj, &opts.out.join(&name), opts.rate_hz)?;
        drives.push(DriveInfo {
            file: name,
            place: file
                .strip_prefix(&opts.input)
                .unwrap_or(file)
                .display()
                .to_string(),
            steps: traj.frames.len() as u64,
            collisions,
        });
        progress(k + 1, files.len());
    }
    let manifest = Manifest {
        format: FORMAT,
        source: "recon".into(),
        seed: None,
        rate_hz: opts.rate_hz,
        vehicle: VehicleInfo {
            name: JACKAL.into(),
            max_speed: opts.max_speed,
            max_yaw_rate: opts.max_yaw_rate,
            camera_height: opts.camera_height,
        },
        drives,
    };
    manifest.write(&opts.out)?;
    Ok(manifest)
}
