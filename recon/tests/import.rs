//! The importer on small files written here in RECON's layout (the real dataset cannot be
//! downloaded in CI): images as numpy-style fixed-length byte strings in one file and as
//! variable-length byte arrays in the other, as h5py writes either.

use std::path::Path;

use fastrlap_core::dataset::{MODE_EXPLORE, MODE_RECOVER, Manifest};
use fastrlap_core::recording::Recording;
use fastrlap_recon::{ImportOptions, SIZE, import, read_trajectory};
use hdf5::types::{FixedAscii, VarLenArray};
use hdf5_metno as hdf5;
use ndarray::Array2;

const STEPS: usize = 6;
const W: usize = 64;
const H: usize = 48;

/// A test card: left half red, right half blue, brighter each step.
fn jpeg(step: usize) -> Vec<u8> {
    let mut rgb = vec![0u8; W * H * 3];
    for y in 0..H {
        for x in 0..W {
            let p = (y * W + x) * 3;
            let v = (100 + 20 * step) as u8;
            if x < W / 2 {
                rgb[p] = v;
            } else {
                rgb[p + 2] = v;
            }
        }
    }
    let mut out = Vec::new();
    jpeg_encoder::Encoder::new(&mut out, 95)
        .encode(&rgb, W as u16, H as u16, jpeg_encoder::ColorType::Rgb)
        .unwrap();
    out
}

fn write_recon(path: &Path, fixed_strings: bool) {
    let f = hdf5::File::create(path).unwrap();
    let images = f.create_group("images").unwrap();
    let jpegs: Vec<Vec<u8>> = (0..STEPS).map(jpeg).collect();
    if fixed_strings {
        // SAFETY: JPEG bytes are not ASCII, but a fixed-length HDF5 string holds any bytes;
        // this is how numpy's `S` arrays arrive through h5py.
        let data: Vec<FixedAscii<8192>> = jpegs
            .iter()
            .map(|j| {
                #[allow(unsafe_code)]
                unsafe {
                    FixedAscii::<8192>::from_ascii_unchecked(j)
                }
            })
            .collect();
        images
            .new_dataset_builder()
            .with_data(&data)
            .create("rgb_left")
            .unwrap();
    } else {
        let data: Vec<VarLenArray<u8>> = jpegs.iter().map(|j| VarLenArray::from_slice(j)).collect();
        images
            .new_dataset_builder()
            .with_data(&data)
            .create("rgb_left")
            .unwrap();
    }
    let jackal = f.create_group("jackal").unwrap();
    // Driving along +y (yaw pi/2) from (10, 20): 0.5 m per step.
    let position = Array2::from_shape_fn((STEPS, 3), |(i, k)| match k {
        0 => 10.0,
        1 => 20.0 + 0.5 * i as f64,
        _ => 0.0,
    });
    jackal
        .new_dataset_builder()
        .with_data(&position)
        .create("position")
        .unwrap();
    let yaw = vec![std::f64::consts::FRAC_PI_2; STEPS];
    jackal
        .new_dataset_builder()
        .with_data(&yaw)
        .create("yaw")
        .unwrap();
    let v = vec![1.5f64; STEPS];
    jackal
        .new_dataset_builder()
        .with_data(&v)
        .create("linear_velocity")
        .unwrap();
    let w = vec![0.1f64; STEPS];
    jackal
        .new_dataset_builder()
        .with_data(&w)
        .create("angular_velocity")
        .unwrap();
    let commands = f.create_group("commands").unwrap();
    let cv: Vec<f64> = (0..STEPS).map(|i| 0.25 * i as f64).collect();
    commands
        .new_dataset_builder()
        .with_data(&cv)
        .create("linear_velocity")
        .unwrap();
    let cw = vec![-0.3f64; STEPS];
    commands
        .new_dataset_builder()
        .with_data(&cw)
        .create("angular_velocity")
        .unwrap();
    let collision = f.create_group("collision").unwrap();
    let any: Vec<u8> = (0..STEPS).map(|i| u8::from(i == 3 || i == 4)).collect();
    collision
        .new_dataset_builder()
        .with_data(&any)
        .create("any")
        .unwrap();
}

#[test]
fn converts_recon_files_to_the_dataset_layout() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("recon_release");
    std::fs::create_dir_all(input.join("sub")).unwrap();
    write_recon(&input.join("a.hdf5"), true);
    write_recon(&input.join("sub/b.hdf5"), false);

    let a = read_trajectory(&input.join("a.hdf5")).unwrap();
    let b = read_trajectory(&input.join("sub/b.hdf5")).unwrap();
    assert_eq!(a, b, "both storages of the images read the same");
    assert_eq!(a.frames.len(), STEPS);
    let f = &a.frames[2];
    assert_eq!(f.len(), SIZE * SIZE * 3);
    // Red on the left, blue on the right, as drawn (JPEG is lossy: within a few levels).
    let px = |x: usize, y: usize, k: usize| i32::from(f[(y * SIZE + x) * 3 + k]);
    assert!((px(10, 64, 0) - 140).abs() < 8 && px(10, 64, 2) < 10);
    assert!((px(117, 64, 2) - 140).abs() < 8 && px(117, 64, 0) < 10);

    let out = dir.path().join("dataset");
    let mut calls = Vec::new();
    let m = import(
        &ImportOptions {
            input: input.clone(),
            out: out.clone(),
            rate_hz: 5.0,
            max_speed: 2.0,
            max_yaw_rate: 1.5,
            camera_height: 0.4,
        },
        |done, total| calls.push((done, total)),
    )
    .unwrap();
    assert_eq!(calls, vec![(1, 2), (2, 2)]);
    assert_eq!(m, Manifest::read(&out).unwrap());
    assert_eq!(m.source, "recon");
    assert_eq!(m.steps(), 2 * STEPS as u64);
    assert_eq!(m.drives[1].place, "sub/b.hdf5");
    assert_eq!(m.drives[0].collisions, 1, "steps 3-4 are one collision");

    let rec = Recording::read(&out.join(&m.drives[0].file), None, true).unwrap();
    assert_eq!(rec.car, "jackal");
    assert_eq!(
        (rec.frames.len(), rec.states.len(), rec.commands.len()),
        (STEPS, STEPS, STEPS)
    );
    assert_eq!(rec.frames[2].rgb, a.frames[2]);
    // Poses in the frame of the first one: straight ahead along x.
    let last = rec.states[STEPS - 1].pose;
    assert!((last[0] - 2.5).abs() < 1e-5 && last[1].abs() < 1e-5 && last[2].abs() < 1e-6);
    assert_eq!(rec.states[1].velocity, [1.5, 0.0, 0.0]);
    assert_eq!(rec.states[1].gyro[2], 0.1);
    assert_eq!(rec.commands[4].speed, 1.0);
    assert_eq!(rec.commands[4].steering, -0.3);
    let modes: Vec<&str> = rec.commands.iter().map(|c| c.mode.as_str()).collect();
    assert_eq!(
        modes,
        [
            MODE_EXPLORE,
            MODE_EXPLORE,
            MODE_EXPLORE,
            MODE_RECOVER,
            MODE_RECOVER,
            MODE_EXPLORE
        ]
    );
    assert_eq!(rec.states[3].capture_ns, 600_000_000, "5 Hz");
}

#[test]
fn refuses_files_that_are_not_recon() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("other.hdf5");
    {
        let f = hdf5::File::create(&path).unwrap();
        f.new_dataset_builder()
            .with_data(&[1.0f64, 2.0])
            .create("x")
            .unwrap();
    }
    let err = format!("{:#}", read_trajectory(&path).unwrap_err());
    assert!(
        err.contains("images/rgb_left") && err.contains("other.hdf5"),
        "{err}"
    );
    // Lengths that disagree are named.
    let short = dir.path().join("short.hdf5");
    write_recon(&short, false);
    {
        let f = hdf5::File::open_rw(&short).unwrap();
        f.unlink("jackal/yaw").unwrap();
        f.group("jackal")
            .unwrap()
            .new_dataset_builder()
            .with_data(&[0.0f64; 2])
            .create("yaw")
            .unwrap();
    }
    let err = format!("{:#}", read_trajectory(&short).unwrap_err());
    assert!(
        err.contains("jackal/yaw") && err.contains("2 steps"),
        "{err}"
    );
    let not_hdf5 = dir.path().join("junk.hdf5");
    std::fs::write(&not_hdf5, b"not hdf5").unwrap();
    let err = format!("{:#}", read_trajectory(&not_hdf5).unwrap_err());
    assert!(
        err.contains("cannot open") && err.contains("junk.hdf5"),
        "{err}"
    );
}
