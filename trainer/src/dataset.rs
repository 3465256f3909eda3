//! The prior dataset the encoder is pre-trained on (layout: `fastrlap_core::dataset`):
//! `generate` makes one in the simulator, standing in for RECON (`fastrlap-recon` converts
//! RECON itself to the same layout); `load` reads one into memory for pre-training.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use anyhow::{Context, Result, bail};
use fastrlap_core::recording::McapLog;
use fastrlap_core::recording::{CommandRecord, Recording, StateRecord, TruthRecord};
use fastrlap_sim::explorer::Explorer;
use fastrlap_sim::rover::{Rover, RoverParams};
use fastrlap_sim::world::QueryScratch;
use fastrlap_sim::{FRAME_BYTES, FRAME_SIZE, Scene, worlds};
use rand::{RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use rayon::prelude::*;

use crate::progress::Progress;

pub use fastrlap_core::dataset::{
    DriveInfo, FORMAT, MANIFEST, MODE_EXPLORE, MODE_RECOVER, Manifest, VehicleInfo,
};

/// The vehicle's name in the generated files (their topics are `/fastrlap/rover/...`).
pub const ROVER: &str = "rover";

/// What `generate` makes.
#[derive(Debug, Clone)]
pub struct GenerateOptions {
    pub worlds: usize,
    pub hours: f64,
    pub seed: u64,
    pub out: PathBuf,
}

/// The seed of world `index` of a dataset seeded with `seed`.
fn world_seed(seed: u64, index: usize) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(index as u64)
        .rotate_left(17)
}

const STEP_NS: u64 = 100_000_000;

/// Drives the rover through `steps` control steps in world `index`, into `path`.
fn drive(seed: u64, index: usize, steps: u64, path: &Path, done: &AtomicU64) -> Result<DriveInfo> {
    let ws = world_seed(seed, index);
    let place = worlds::generate(ws);
    let params = RoverParams::default();
    let scene = Arc::new(Scene::new(place.track.clone(), &params.camera));
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(ws ^ 0xd1a5);
    let start = place
        .free_point(&scene.world, 0.8, &mut rng, &mut QueryScratch::default())
        .with_context(|| format!("world {} has no free spot to start", place.track.name))?;
    let yaw = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
    let mut rover = Rover::new(scene, params, [start.x, start.y, yaw], ws);
    let mut explorer = Explorer::new(&place, &rover, &mut rng);
    let log = McapLog::create(path, ROVER)?;
    let mut frame = vec![0u8; FRAME_BYTES];
    let mut collided = false;
    for k in 0..steps {
        let t = k * STEP_NS;
        let r = *rover.reading();
        let f = |v: [f64; 3]| v.map(|x| x as f32);
        log.state(StateRecord {
            seq: k,
            capture_ns: t,
            instance: 0,
            sensor_time_s: rover.time(),
            accel: f(r.accel),
            accel_peak_horizontal: r.accel_peak_horizontal as f32,
            gyro: f(r.gyro),
            velocity: f(r.velocity),
            pose: f(r.pose),
            wheel_speed: r.wheel_speed as f32,
            estop: false,
        });
        rover.render(&mut frame);
        log.camera(t, FRAME_SIZE as u32, FRAME_SIZE as u32, &frame);
        let s = *rover.state();
        log.truth(TruthRecord {
            seq: k,
            capture_ns: t,
            instance: 0,
            sim_time_s: rover.time(),
            pose: [s.position.x, s.position.y, s.yaw],
            velocity: [s.velocity.x, s.velocity.y],
            progress_m: 0.0,
            distance_m: 0.0,
            last_lap_s: 0.0,
            laps: 0,
            collisions: rover.collisions(),
        });
        let input = explorer.command(&place, &rover, collided, &mut rng);
        log.command(CommandRecord {
            seq: k,
            capture_ns: t,
            answers_seq: k,
            answers_capture_ns: t,
            speed: input.speed as f32,
            steering: input.yaw_rate as f32,
            mode: explorer.mode().name().to_string(),
        });
        collided = rover.step(input);
        done.fetch_add(1, Ordering::Relaxed);
    }
    log.close()?;
    Ok(DriveInfo {
        file: path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
        place: place.track.name.clone(),
        steps,
        collisions: rover.collisions(),
    })
}

/// Generates the dataset: `hours` of driving split evenly over `worlds` worlds, all cores.
pub fn generate(opts: &GenerateOptions) -> Result<Manifest> {
    if opts.worlds == 0 || opts.hours.is_nan() || opts.hours <= 0.0 {
        bail!("--worlds and --hours must be positive");
    }
    let rover = RoverParams::default();
    let rate_hz = rover.control_hz;
    let total = (opts.hours * 3600.0 * rate_hz).round() as u64;
    let per_world = total / opts.worlds as u64;
    if per_world < 10 {
        bail!(
            "{} hours over {} worlds is under a second per world",
            opts.hours,
            opts.worlds
        );
    }
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("cannot create {}", opts.out.display()))?;
    if opts.out.join(MANIFEST).exists() {
        bail!(
            "{} already holds a dataset; choose another --out or remove it",
            opts.out.display()
        );
    }
    let done = AtomicU64::new(0);
    let all = per_world * opts.worlds as u64;
    let (tx, rx) = std::sync::mpsc::channel();
    let done = &done;
    let drives = std::thread::scope(|scope| {
        let watcher = scope.spawn(move || {
            let mut bar = Progress::new("generating", all);
            while rx
                .recv_timeout(std::time::Duration::from_millis(250))
                .is_err()
            {
                bar.set(done.load(Ordering::Relaxed), "steps");
            }
            bar.set(done.load(Ordering::Relaxed), "steps");
        });
        let drives: Result<Vec<DriveInfo>> = (0..opts.worlds)
            .into_par_iter()
            .map(|i| {
                let path = opts.out.join(format!("drive-{i:04}.mcap"));
                drive(opts.seed, i, per_world, &path, done)
            })
            .collect();
        let _ = tx.send(());
        let _ = watcher.join();
        drives
    })?;
    let manifest = Manifest {
        format: FORMAT,
        source: "simulator".into(),
        seed: Some(opts.seed),
        rate_hz,
        vehicle: VehicleInfo {
            name: ROVER.into(),
            max_speed: rover.max_speed,
            max_yaw_rate: rover.max_yaw_rate,
            camera_height: rover.camera.mount_height,
        },
        drives,
    };
    manifest.write(&opts.out)?;
    Ok(manifest)
}

/// One drive in memory: frames and the records that go with each.
#[derive(Debug, Clone)]
pub struct Drive {
    pub place: String,
    /// `len` frames of `FRAME_BYTES` each.
    pub frames: Vec<u8>,
    pub states: Vec<StateRecord>,
    pub commands: Vec<CommandRecord>,
}

impl Drive {
    pub fn len(&self) -> usize {
        self.states.len()
    }

    pub fn is_empty(&self) -> bool {
        self.states.is_empty()
    }

    pub fn frame(&self, i: usize) -> &[u8] {
        &self.frames[i * FRAME_BYTES..(i + 1) * FRAME_BYTES]
    }
}

/// Reads a dataset folder's manifest.
pub fn manifest(dir: &Path) -> Result<Manifest> {
    Manifest::read(dir).with_context(|| {
        format!(
            "{} is not a dataset folder (make one with `fastrlap-trainer dataset generate` \
             or `fastrlap-import-recon`)",
            dir.display()
        )
    })
}

/// Reads every drive of a dataset folder, checking that each step has its frame, state and
/// command.
pub fn load(dir: &Path) -> Result<(Manifest, Vec<Drive>)> {
    let manifest = manifest(dir)?;
    let drives = manifest
        .drives
        .par_iter()
        .map(|d| {
            let path = dir.join(&d.file);
            let rec = Recording::read(&path, None, true)?;
            let n = rec.states.len();
            if rec.frames.len() != n || rec.commands.len() != n {
                bail!(
                    "{}: {} frames, {} states and {} commands (one each per step expected)",
                    path.display(),
                    rec.frames.len(),
                    n,
                    rec.commands.len()
                );
            }
            let mut frames = Vec::with_capacity(n * FRAME_BYTES);
            for (i, f) in rec.frames.iter().enumerate() {
                if f.rgb.len() != FRAME_BYTES {
                    bail!(
                        "{}: frame {i} is {}x{}, expected {FRAME_SIZE}x{FRAME_SIZE}",
                        path.display(),
                        f.width,
                        f.height
                    );
                }
                frames.extend_from_slice(&f.rgb);
            }
            for (i, (s, c)) in rec.states.iter().zip(&rec.commands).enumerate() {
                if c.answers_seq != s.seq {
                    bail!(
                        "{}: command {i} answers state {} but follows state {}",
                        path.display(),
                        c.answers_seq,
                        s.seq
                    );
                }
            }
            Ok(Drive {
                place: d.place.clone(),
                frames,
                states: rec.states,
                commands: rec.commands,
            })
        })
        .collect::<Result<Vec<_>>>()?;
    Ok((manifest, drives))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn make(dir: &Path, seed: u64) -> Manifest {
        generate(&GenerateOptions {
            worlds: 2,
            hours: 60.0 / 3600.0,
            seed,
            out: dir.to_path_buf(),
        })
        .expect("generates")
    }

    #[test]
    fn the_same_seed_gives_the_same_dataset() {
        let (a, b, c) = (
            tempfile::tempdir().unwrap(),
            tempfile::tempdir().unwrap(),
            tempfile::tempdir().unwrap(),
        );
        let ma = make(a.path(), 3);
        assert_eq!(ma.steps(), 600);
        assert_eq!(ma, make(b.path(), 3));
        let (_, da) = load(a.path()).unwrap();
        let (_, db) = load(b.path()).unwrap();
        for (x, y) in da.iter().zip(&db) {
            assert_eq!(x.frames, y.frames);
            assert_eq!(x.states, y.states);
            assert_eq!(x.commands, y.commands);
        }
        make(c.path(), 4);
        let (_, dc) = load(c.path()).unwrap();
        assert_ne!(dc[0].states, da[0].states, "another seed, another dataset");
        // The rover moves and its speed stays within its build.
        let moved = da[0].states.last().unwrap().pose;
        assert!(moved[0].hypot(moved[1]) > 0.5, "{moved:?}");
        assert!(
            da.iter()
                .flat_map(|d| &d.states)
                .all(|s| s.velocity[0].abs() < 1.7)
        );
    }

    #[test]
    fn refuses_a_folder_that_holds_a_dataset_and_a_missing_one() {
        let dir = tempfile::tempdir().unwrap();
        make(dir.path(), 1);
        let again = generate(&GenerateOptions {
            worlds: 1,
            hours: 0.01,
            seed: 1,
            out: dir.path().to_path_buf(),
        });
        assert!(again.unwrap_err().to_string().contains("already holds"));
        let missing = load(&dir.path().join("nothing")).unwrap_err();
        assert!(
            format!("{missing:#}").contains("dataset.json"),
            "{missing:#}"
        );
    }
}
