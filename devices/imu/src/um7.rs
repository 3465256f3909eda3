//! The UM7 (Redshift Labs, CH Robotics before) binary protocol: `s n p`, a packet type byte
//! (bit 7 has data, bit 6 batch, bits 5..2 batch length, bit 0 command failed), a register
//! address, 4 bytes per register (big-endian), and a big-endian u16 sum of every byte
//! before it. Processed gyro (deg/s) sits at 0x61-0x63 and processed acceleration (g) at
//! 0x65-0x67, IEEE floats; the UM7 broadcasts them at the rates set in its CREG_COM_RATES
//! registers (set those to 100 Hz or more with Redshift's Serial Interface).
//!
//! The driver reads the broadcasts: a sample is one gyro and one acceleration reading.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use fastrlap_serial::{HasLink, LinkHealth, SerialError, SerialPort, Worker, lock};

use crate::{G, ImuWindow, SharedImu};

pub const GYRO_PROC_X: u8 = 0x61;
pub const ACCEL_PROC_X: u8 = 0x65;
pub const MAX_BATCH: usize = 15;
/// No packet for this long on an open link: the UM7 is taken as gone.
const SILENT_AFTER: Duration = Duration::from_millis(500);

/// One packet: its address and registers.
#[derive(Debug, Clone, PartialEq)]
pub struct Packet {
    pub address: u8,
    pub registers: Vec<[u8; 4]>,
    pub command_failed: bool,
}

impl Packet {
    /// Register `address + i` as an IEEE float.
    pub fn float(&self, i: usize) -> Option<f32> {
        self.registers.get(i).map(|r| f32::from_be_bytes(*r))
    }
}

/// The bytes of a packet carrying `registers` from `address` on.
pub fn encode(address: u8, registers: &[[u8; 4]]) -> Vec<u8> {
    assert!(
        registers.len() <= MAX_BATCH,
        "a UM7 batch is at most 15 registers"
    );
    let mut pt = 0u8;
    if !registers.is_empty() {
        pt |= 0x80;
    }
    if registers.len() > 1 {
        pt |= 0x40 | ((registers.len() as u8) << 2);
    }
    let mut out = vec![b's', b'n', b'p', pt, address];
    for r in registers {
        out.extend_from_slice(r);
    }
    let sum: u16 = out.iter().map(|&b| u16::from(b)).fold(0, u16::wrapping_add);
    out.extend_from_slice(&sum.to_be_bytes());
    out
}

/// Floats as UM7 registers.
pub fn floats(values: &[f32]) -> Vec<[u8; 4]> {
    values.iter().map(|v| v.to_be_bytes()).collect()
}

/// Splits the byte stream into packets, skipping garbage and bad checksums.
#[derive(Debug, Default)]
pub struct Decoder {
    buf: Vec<u8>,
    pub rejected: u64,
}

impl Decoder {
    pub fn push(&mut self, bytes: &[u8]) {
        self.buf.extend_from_slice(bytes);
    }

    /// Bytes held for a packet not yet complete: once the complete ones are taken, fewer
    /// than the largest packet (15 registers), whatever arrived.
    pub fn pending(&self) -> usize {
        self.buf.len()
    }

    pub fn clear(&mut self) {
        self.buf.clear();
    }

    pub fn next_packet(&mut self) -> Option<Packet> {
        loop {
            if self.buf.len() < 3 {
                return None;
            }
            if &self.buf[..3] != b"snp" {
                self.buf.remove(0);
                self.rejected += 1;
                continue;
            }
            if self.buf.len() < 5 {
                return None;
            }
            let pt = self.buf[3];
            let count = match (pt & 0x80 != 0, pt & 0x40 != 0) {
                (false, _) => 0,
                (true, false) => 1,
                (true, true) => usize::from((pt >> 2) & 0x0F),
            };
            let total = 5 + 4 * count + 2;
            if self.buf.len() < total {
                return None;
            }
            let sum: u16 = self.buf[..total - 2]
                .iter()
                .map(|&b| u16::from(b))
                .fold(0, u16::wrapping_add);
            if sum != u16::from_be_bytes([self.buf[total - 2], self.buf[total - 1]]) {
                self.buf.remove(0);
                self.rejected += 1;
                continue;
            }
            let registers = self.buf[5..5 + 4 * count]
                .chunks_exact(4)
                .map(|c| [c[0], c[1], c[2], c[3]])
                .collect();
            let packet = Packet {
                address: self.buf[4],
                registers,
                command_failed: pt & 1 != 0,
            };
            self.buf.drain(..total);
            return Some(packet);
        }
    }
}

/// Pairs gyro and acceleration broadcasts into samples (m/s^2, rad/s).
#[derive(Debug, Default)]
pub struct Samples {
    gyro: Option<[f64; 3]>,
    accel: Option<[f64; 3]>,
}

impl Samples {
    /// A sample once both halves have arrived (a batch from 0x61 carries both at once).
    pub fn packet(&mut self, p: &Packet) -> Option<([f64; 3], [f64; 3])> {
        let three = |from: usize| -> Option<[f64; 3]> {
            Some([
                f64::from(p.float(from)?),
                f64::from(p.float(from + 1)?),
                f64::from(p.float(from + 2)?),
            ])
        };
        match p.address {
            GYRO_PROC_X => {
                self.gyro = three(0).map(|w| w.map(f64::to_radians));
                // The "all processed" batch: gyro x, y, z, time, then accel x, y, z.
                if let Some(a) = three(4) {
                    self.accel = Some(a.map(|g| g * G));
                }
            }
            ACCEL_PROC_X => self.accel = three(0).map(|a| a.map(|g| g * G)),
            _ => return None,
        }
        match (self.gyro, self.accel) {
            (Some(w), Some(a)) => {
                self.gyro = None;
                self.accel = None;
                Some((a, w))
            }
            _ => None,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Um7Settings {
    pub port: PathBuf,
    pub baud: u32,
}

#[derive(Debug, Clone, Default)]
pub struct Um7Status {
    pub link: LinkHealth,
    pub samples: u64,
    pub rejected: u64,
}

struct Shared {
    status: Mutex<Um7Status>,
    imu: SharedImu,
}

/// A running UM7 driver.
pub struct Um7 {
    shared: Arc<Shared>,
    _worker: Worker,
}

#[derive(Debug, thiserror::Error)]
enum Fault {
    #[error(transparent)]
    Serial(#[from] SerialError),
    #[error("the UM7 is silent (no gyro or acceleration broadcast for {0:?})")]
    Silent(Duration),
}

impl Um7 {
    pub fn start(settings: Um7Settings) -> std::io::Result<Um7> {
        let shared = Arc::new(Shared {
            status: Mutex::new(Um7Status::default()),
            imu: SharedImu::default(),
        });
        let worker = {
            let shared = shared.clone();
            Worker::spawn("um7", move |stop| run(&settings, &shared, stop))?
        };
        Ok(Um7 {
            shared,
            _worker: worker,
        })
    }

    pub fn status(&self) -> Um7Status {
        lock(&self.shared.status).clone()
    }

    /// The samples since the last call.
    pub fn take(&self) -> ImuWindow {
        self.shared.imu.take()
    }
}

fn run(settings: &Um7Settings, shared: &Shared, stop: &AtomicBool) {
    fastrlap_serial::keep_connected("UM7", &settings.port, stop, &shared.status, || {
        session(settings, shared, stop)
    });
}

impl HasLink for Um7Status {
    fn link(&mut self) -> &mut LinkHealth {
        &mut self.link
    }
}

fn session(settings: &Um7Settings, shared: &Shared, stop: &AtomicBool) -> Result<(), Fault> {
    let mut port = SerialPort::open(&settings.port, settings.baud)?;
    let mut decoder = Decoder::default();
    let mut samples = Samples::default();
    let mut buf = [0u8; 1024];
    let mut last_sample = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        let n = port.read(&mut buf, Duration::from_millis(20))?;
        let before = decoder.rejected;
        decoder.push(&buf[..n]);
        let mut got = 0u64;
        while let Some(p) = decoder.next_packet() {
            if let Some((accel, gyro)) = samples.packet(&p) {
                shared.imu.add(accel, gyro);
                got += 1;
            }
        }
        let mut status = lock(&shared.status);
        status.rejected += decoder.rejected - before;
        if got > 0 {
            last_sample = Instant::now();
            status.samples += got;
            if !status.link.connected {
                tracing::info!(port = %settings.port.display(), "UM7 connected");
                status.link.connected = true;
            }
        }
        drop(status);
        if last_sample.elapsed() > SILENT_AFTER {
            return Err(Fault::Silent(SILENT_AFTER));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn packets_round_trip_through_garbage_and_bad_sums() {
        let gyro = encode(GYRO_PROC_X, &floats(&[0.0, 0.0, 90.0, 1.5]));
        let accel = encode(ACCEL_PROC_X, &floats(&[0.5, 0.0, 1.0, 1.5]));
        // A batch of 4 registers: has data, batch, length 4.
        assert_eq!(gyro[3], 0x80 | 0x40 | (4 << 2));
        let mut bad = accel.clone();
        bad[8] ^= 0x10;
        let mut stream = b"xxsn".to_vec();
        stream.extend(&gyro);
        stream.extend(&bad);
        stream.extend(&accel);
        let mut d = Decoder::default();
        let mut s = Samples::default();
        let mut got = Vec::new();
        for chunk in stream.chunks(3) {
            d.push(chunk);
            while let Some(p) = d.next_packet() {
                got.extend(s.packet(&p));
            }
        }
        assert_eq!(got.len(), 1);
        let (a, w) = got[0];
        assert!((a[0] - 0.5 * G).abs() < 1e-6 && (a[2] - G).abs() < 1e-6);
        assert!((w[2] - std::f64::consts::FRAC_PI_2).abs() < 1e-6);
        assert!(d.rejected > 0);
    }

    #[test]
    fn the_all_processed_batch_is_one_sample() {
        let p = encode(
            GYRO_PROC_X,
            &floats(&[1.0, 2.0, 3.0, 0.1, 0.0, 0.0, 1.0, 0.1, 0.2, 0.3, 0.4, 0.1]),
        );
        let mut d = Decoder::default();
        d.push(&p);
        let packet = d.next_packet().unwrap();
        assert_eq!(packet.registers.len(), 12);
        let (a, w) = Samples::default().packet(&packet).unwrap();
        assert!((a[2] - G).abs() < 1e-6 && (w[0] - 1f64.to_radians()).abs() < 1e-9);
    }
}
