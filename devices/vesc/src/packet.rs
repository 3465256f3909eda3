//! VESC packet framing: `0x02 len` (payloads up to 255 bytes) or `0x03 len_hi len_lo`, the
//! payload (command id first), its CRC16-XMODEM big-endian, then `0x03`.

/// Longest payload the decoder accepts. The replies the car asks for are under 64 bytes;
/// a bound this small keeps a garbage length byte from stalling the stream for long.
pub const MAX_PAYLOAD: usize = 512;

/// CRC16-XMODEM (polynomial 0x1021, initial value 0, no reflection).
pub fn crc16(data: &[u8]) -> u16 {
    let mut crc: u16 = 0;
    for &b in data {
        crc ^= u16::from(b) << 8;
        for _ in 0..8 {
            crc = if crc & 0x8000 != 0 {
                (crc << 1) ^ 0x1021
            } else {
                crc << 1
            };
        }
    }
    crc
}

/// The framed packet of `payload` (1 to 65535 bytes: the payloads this crate builds).
pub fn frame(payload: &[u8]) -> Vec<u8> {
    assert!(
        !payload.is_empty() && payload.len() <= usize::from(u16::MAX),
        "a VESC payload is 1 to 65535 bytes, got {}",
        payload.len()
    );
    let mut out = Vec::with_capacity(payload.len() + 6);
    match u8::try_from(payload.len()) {
        Ok(n) => out.extend_from_slice(&[2, n]),
        Err(_) => {
            out.push(3);
            out.extend_from_slice(&(payload.len() as u16).to_be_bytes());
        }
    }
    out.extend_from_slice(payload);
    out.extend_from_slice(&crc16(payload).to_be_bytes());
    out.push(3);
    out
}

/// What the decoder threw away, for the logs: a noisy link shows here, never as a panic.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecodeStats {
    /// Packets decoded.
    pub packets: u64,
    /// Bytes skipped while looking for a packet start.
    pub skipped_bytes: u64,
    /// Packets whose CRC did not match (corrupt or truncated).
    pub bad_crc: u64,
    /// Packets without the end byte.
    pub bad_end: u64,
    /// Headers announcing an empty or too long payload.
    pub bad_length: u64,
}

impl DecodeStats {
    /// Everything that was not a good packet.
    pub fn rejected(&self) -> u64 {
        self.skipped_bytes + self.bad_crc + self.bad_end + self.bad_length
    }
}

/// Splits a byte stream into payloads, resynchronising after garbage.
#[derive(Debug, Default)]
pub struct Decoder {
    buf: Vec<u8>,
    stats: DecodeStats,
}

impl Decoder {
    pub fn new() -> Decoder {
        Decoder::default()
    }

    /// Appends bytes read from the link.
    pub fn push(&mut self, bytes: &[u8]) {
        self.buf.extend_from_slice(bytes);
    }

    /// Bytes held for a packet not yet complete: once the complete ones are taken, fewer
    /// than the largest packet (6 bytes of framing and `MAX_PAYLOAD`), whatever arrived.
    pub fn pending(&self) -> usize {
        self.buf.len()
    }

    pub fn stats(&self) -> DecodeStats {
        self.stats
    }

    /// Forgets a partial packet (after a reconnect).
    pub fn clear(&mut self) {
        self.buf.clear();
    }

    /// The next complete payload, if one has arrived.
    pub fn next_payload(&mut self) -> Option<Vec<u8>> {
        loop {
            let start = self.buf.first().copied()?;
            let header = match start {
                2 => 2,
                3 => 3,
                _ => {
                    self.skip(1);
                    self.stats.skipped_bytes += 1;
                    continue;
                }
            };
            if self.buf.len() < header {
                return None;
            }
            let len = if header == 2 {
                usize::from(self.buf[1])
            } else {
                usize::from(u16::from_be_bytes([self.buf[1], self.buf[2]]))
            };
            if len == 0 || len > MAX_PAYLOAD {
                self.stats.bad_length += 1;
                self.skip(1);
                continue;
            }
            let total = header + len + 3;
            if self.buf.len() < total {
                return None;
            }
            let payload = &self.buf[header..header + len];
            let crc = u16::from_be_bytes([self.buf[header + len], self.buf[header + len + 1]]);
            if self.buf[total - 1] != 3 {
                self.stats.bad_end += 1;
                self.skip(1);
                continue;
            }
            if crc != crc16(payload) {
                self.stats.bad_crc += 1;
                self.skip(1);
                continue;
            }
            let payload = payload.to_vec();
            self.skip(total);
            self.stats.packets += 1;
            return Some(payload);
        }
    }

    fn skip(&mut self, n: usize) {
        self.buf.drain(..n);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decode_all(bytes: &[u8]) -> (Vec<Vec<u8>>, DecodeStats) {
        let mut d = Decoder::new();
        d.push(bytes);
        let mut out = Vec::new();
        while let Some(p) = d.next_payload() {
            out.push(p);
        }
        (out, d.stats())
    }

    #[test]
    fn the_crc_is_xmodem() {
        assert_eq!(crc16(b"123456789"), 0x31C3);
    }

    /// Bytes computed independently of this code (a separate CRC implementation), and the
    /// GET_VALUES request every VESC library sends.
    #[test]
    fn frames_match_known_bytes() {
        assert_eq!(frame(&[4]), [0x02, 0x01, 0x04, 0x40, 0x84, 0x03]);
        assert_eq!(
            frame(&[8, 0x00, 0x00, 0x10, 0x68]),
            [0x02, 0x05, 0x08, 0x00, 0x00, 0x10, 0x68, 0xEC, 0xF0, 0x03]
        );
        assert_eq!(frame(&[30]), [0x02, 0x01, 0x1E, 0xF3, 0xFF, 0x03]);
        let long: Vec<u8> = (0..300u32).map(|i| i as u8).collect();
        let f = frame(&long);
        assert_eq!(&f[..3], &[0x03, 0x01, 0x2C]);
        assert_eq!(&f[f.len() - 3..], &[0xC1, 0x76, 0x03]);
    }

    #[test]
    fn packets_split_anywhere_come_out_whole() {
        let mut stream = frame(&[4]);
        stream.extend(frame(&[8, 1, 2, 3, 4]));
        for cut in 0..stream.len() {
            let mut d = Decoder::new();
            d.push(&stream[..cut]);
            let mut got = Vec::new();
            while let Some(p) = d.next_payload() {
                got.push(p);
            }
            d.push(&stream[cut..]);
            while let Some(p) = d.next_payload() {
                got.push(p);
            }
            assert_eq!(got, vec![vec![4], vec![8, 1, 2, 3, 4]], "cut at {cut}");
        }
    }

    #[test]
    fn garbage_truncation_and_bad_crcs_are_counted_and_skipped() {
        let good = frame(&[0, 6, 2]);
        let mut stream = vec![0xFF, 0x00, 0x55];
        // Truncated: the head of a packet, then a good one.
        stream.extend_from_slice(&good[..4]);
        stream.extend_from_slice(&good);
        // Corrupt CRC.
        let mut bad = good.clone();
        bad[3] ^= 0x40;
        stream.extend_from_slice(&bad);
        // Bad end byte.
        let mut end = good.clone();
        *end.last_mut().unwrap() = 0x07;
        stream.extend_from_slice(&end);
        // A header claiming far too much.
        stream.extend_from_slice(&[3, 0xFF, 0xFF]);
        stream.extend_from_slice(&good);
        // A corrupt byte can read as a long header whose length runs past what has
        // arrived: the packets behind it are delayed until the bytes come, never lost.
        stream.extend_from_slice(&[0; MAX_PAYLOAD + 6]);
        let (got, stats) = decode_all(&stream);
        assert_eq!(got, vec![vec![0, 6, 2], vec![0, 6, 2]]);
        assert_eq!(stats.packets, 2);
        assert!(stats.bad_crc >= 1 && stats.bad_end >= 1 && stats.bad_length >= 1);
        assert!(stats.skipped_bytes >= 3, "{stats:?}");
    }

    #[test]
    fn random_noise_never_panics() {
        let mut x: u32 = 0x1234_5678;
        let mut noise = Vec::new();
        for _ in 0..200_000 {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            noise.push(x as u8);
        }
        let (_, stats) = decode_all(&noise);
        assert!(stats.rejected() > 0);
    }
}
