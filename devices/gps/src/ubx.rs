//! u-blox UBX: `0xB5 0x62`, class, id, little-endian u16 length, payload, and an 8-bit
//! Fletcher checksum over class to payload. NAV-PVT (0x01 0x07) carries the whole solution.

use crate::{Fix, ParseError};

pub const NAV: u8 = 0x01;
pub const NAV_PVT: u8 = 0x07;
const NAV_PVT_LEN: usize = 92;
/// Longest payload kept: receivers' messages are under 1 KiB.
pub const MAX_PAYLOAD: usize = 1024;

fn checksum(bytes: &[u8]) -> [u8; 2] {
    let (mut a, mut b) = (0u8, 0u8);
    for &x in bytes {
        a = a.wrapping_add(x);
        b = b.wrapping_add(a);
    }
    [a, b]
}

/// The frame of one message.
pub fn frame(class: u8, id: u8, payload: &[u8]) -> Vec<u8> {
    let mut out = vec![0xB5, 0x62, class, id];
    out.extend_from_slice(&(payload.len() as u16).to_le_bytes());
    out.extend_from_slice(payload);
    let ck = checksum(&out[2..]);
    out.extend_from_slice(&ck);
    out
}

/// Splits a byte stream into (class, id, payload), skipping what is not a good frame.
#[derive(Debug, Default)]
pub struct Decoder {
    buf: Vec<u8>,
    /// Bytes or frames thrown away.
    pub rejected: u64,
}

impl Decoder {
    pub fn push(&mut self, bytes: &[u8]) {
        self.buf.extend_from_slice(bytes);
    }

    /// Bytes held for a packet not yet complete: once the complete ones are taken, fewer
    /// than the largest frame (8 bytes of framing and `MAX_PAYLOAD`), whatever arrived.
    pub fn pending(&self) -> usize {
        self.buf.len()
    }

    pub fn clear(&mut self) {
        self.buf.clear();
    }

    pub fn next_message(&mut self) -> Option<(u8, u8, Vec<u8>)> {
        loop {
            if self.buf.len() < 2 {
                return None;
            }
            if self.buf[0] != 0xB5 || self.buf[1] != 0x62 {
                self.buf.remove(0);
                self.rejected += 1;
                continue;
            }
            if self.buf.len() < 6 {
                return None;
            }
            let len = usize::from(u16::from_le_bytes([self.buf[4], self.buf[5]]));
            if len > MAX_PAYLOAD {
                self.buf.remove(0);
                self.rejected += 1;
                continue;
            }
            if self.buf.len() < 8 + len {
                return None;
            }
            if checksum(&self.buf[2..6 + len]) != [self.buf[6 + len], self.buf[7 + len]] {
                self.buf.remove(0);
                self.rejected += 1;
                continue;
            }
            let message = (self.buf[2], self.buf[3], self.buf[6..6 + len].to_vec());
            self.buf.drain(..8 + len);
            return Some(message);
        }
    }
}

fn i32_at(p: &[u8], at: usize) -> i32 {
    i32::from_le_bytes([p[at], p[at + 1], p[at + 2], p[at + 3]])
}

/// Reads a NAV-PVT payload.
pub fn nav_pvt(p: &[u8]) -> Result<Fix, ParseError> {
    if p.len() < NAV_PVT_LEN {
        return Err(ParseError::Malformed("NAV-PVT shorter than 92 bytes"));
    }
    let fix_type = p[20];
    let fix_ok = p[21] & 1 != 0;
    Ok(Fix {
        lon: f64::from(i32_at(p, 24)) * 1e-7,
        lat: f64::from(i32_at(p, 28)) * 1e-7,
        alt: f64::from(i32_at(p, 32)) * 1e-3,
        valid: fix_ok && (2..=4).contains(&fix_type),
        satellites: p[23],
        h_acc: Some(f64::from(u32::from_le_bytes([p[40], p[41], p[42], p[43]])) * 1e-3),
        vel_ne: Some([
            f64::from(i32_at(p, 48)) * 1e-3,
            f64::from(i32_at(p, 52)) * 1e-3,
        ]),
    })
}

/// The receiver's side: a NAV-PVT payload for `fix` (3D fix when valid), for device fakes.
pub fn nav_pvt_payload(fix: &Fix, itow_ms: u32) -> Vec<u8> {
    let mut p = vec![0u8; NAV_PVT_LEN];
    p[0..4].copy_from_slice(&itow_ms.to_le_bytes());
    p[20] = if fix.valid { 3 } else { 0 };
    p[21] = u8::from(fix.valid);
    p[23] = fix.satellites;
    let put = |p: &mut Vec<u8>, at: usize, v: i32| p[at..at + 4].copy_from_slice(&v.to_le_bytes());
    put(&mut p, 24, (fix.lon * 1e7).round() as i32);
    put(&mut p, 28, (fix.lat * 1e7).round() as i32);
    put(&mut p, 32, (fix.alt * 1e3).round() as i32);
    let h_acc = (fix.h_acc.unwrap_or(0.02) * 1e3).round() as u32;
    p[40..44].copy_from_slice(&h_acc.to_le_bytes());
    let [vn, ve] = fix.vel_ne.unwrap_or([0.0, 0.0]);
    put(&mut p, 48, (vn * 1e3).round() as i32);
    put(&mut p, 52, (ve * 1e3).round() as i32);
    p
}

#[cfg(test)]
mod tests {
    use super::*;

    /// CFG-MSG turning GGA off, as u-blox documents it: B5 62 06 01 03 00 F0 00 00 FA 0F.
    #[test]
    fn the_checksum_is_u_blox_fletcher() {
        assert_eq!(
            frame(0x06, 0x01, &[0xF0, 0x00, 0x00]),
            [
                0xB5, 0x62, 0x06, 0x01, 0x03, 0x00, 0xF0, 0x00, 0x00, 0xFA, 0x0F
            ]
        );
    }

    #[test]
    fn nav_pvt_round_trips_through_garbage() {
        let fix = Fix {
            lat: 37.8716321,
            lon: -122.2727123,
            alt: 52.3,
            valid: true,
            satellites: 17,
            h_acc: Some(0.014),
            vel_ne: Some([1.25, -0.5]),
        };
        let mut stream = vec![0xB5, 0x00, 0x62, 0x13];
        stream.extend(frame(NAV, NAV_PVT, &nav_pvt_payload(&fix, 1000)));
        let mut bad = frame(NAV, NAV_PVT, &nav_pvt_payload(&fix, 1100));
        bad[30] ^= 1;
        stream.extend(bad);
        stream.extend(frame(NAV, NAV_PVT, &nav_pvt_payload(&fix, 1200)));
        let mut d = Decoder::default();
        let mut got = Vec::new();
        for chunk in stream.chunks(5) {
            d.push(chunk);
            while let Some(m) = d.next_message() {
                got.push(m);
            }
        }
        assert_eq!(got.len(), 2);
        let back = nav_pvt(&got[0].2).unwrap();
        assert!((back.lat - fix.lat).abs() < 1e-7 && (back.lon - fix.lon).abs() < 1e-7);
        assert_eq!(back.satellites, 17);
        assert!(back.valid);
        assert_eq!(back.vel_ne, Some([1.25, -0.5]));
        assert!(d.rejected > 0);
        assert!(nav_pvt(&[0; 10]).is_err());
    }
}
