//! Append-only files of checksummed frames: the car's spool and the trainer's step store.
//! A crash can leave a torn last frame; reading stops there and the file is cut back to
//! its last whole frame, so everything written before survives.

use std::fs::{File, OpenOptions};
use std::io::{self, Write};
use std::path::{Path, PathBuf};

/// Frame header: payload length, CRC-32 of the rest, and two numbers the owner chooses
/// (the first and last step of a batch), so a file can be indexed without decoding.
const FRAME_HEADER: usize = 4 + 4 + 8 + 8;

#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub first: u64,
    pub last: u64,
    pub payload: Vec<u8>,
}

fn crc(first: u64, last: u64, payload: &[u8]) -> u32 {
    let mut h = crc32fast::Hasher::new();
    h.update(&first.to_le_bytes());
    h.update(&last.to_le_bytes());
    h.update(payload);
    h.finalize()
}

/// Every whole frame of `path`; a torn or corrupt tail is cut off (and reported in the
/// returned count of bytes dropped).
pub fn read_all(path: &Path) -> io::Result<(Vec<Frame>, u64)> {
    let bytes = std::fs::read(path)?;
    let (frames, whole) = split(&bytes);
    let dropped = (bytes.len() - whole) as u64;
    if dropped > 0 {
        OpenOptions::new()
            .write(true)
            .open(path)?
            .set_len(whole as u64)?;
    }
    Ok((frames, dropped))
}

/// The whole frames at the start of `bytes`, and how many bytes they take: reading stops
/// at the first torn or corrupt frame.
pub fn split(bytes: &[u8]) -> (Vec<Frame>, usize) {
    let mut frames = Vec::new();
    let mut at = 0;
    while bytes.len() - at >= FRAME_HEADER {
        let h = &bytes[at..at + FRAME_HEADER];
        let len = u32::from_le_bytes(h[0..4].try_into().expect("4")) as usize;
        let sum = u32::from_le_bytes(h[4..8].try_into().expect("4"));
        let first = u64::from_le_bytes(h[8..16].try_into().expect("8"));
        let last = u64::from_le_bytes(h[16..24].try_into().expect("8"));
        let start = at + FRAME_HEADER;
        let Some(payload) = bytes.get(start..start.saturating_add(len)) else {
            break;
        };
        if crc(first, last, payload) != sum {
            break;
        }
        frames.push(Frame {
            first,
            last,
            payload: payload.to_vec(),
        });
        at = start + len;
    }
    (frames, at)
}

/// An open file that frames are appended to, each made durable before `append` returns.
pub struct FrameWriter {
    file: File,
    path: PathBuf,
    len: u64,
}

impl FrameWriter {
    pub fn open(path: &Path) -> io::Result<FrameWriter> {
        let file = OpenOptions::new().create(true).append(true).open(path)?;
        let len = file.metadata()?.len();
        Ok(FrameWriter {
            file,
            path: path.to_path_buf(),
            len,
        })
    }

    pub fn append(&mut self, first: u64, last: u64, payload: &[u8]) -> io::Result<()> {
        let len = u32::try_from(payload.len())
            .map_err(|_| io::Error::new(io::ErrorKind::InvalidInput, "frame over 4 GiB"))?;
        let mut buf = Vec::with_capacity(FRAME_HEADER + payload.len());
        buf.extend_from_slice(&len.to_le_bytes());
        buf.extend_from_slice(&crc(first, last, payload).to_le_bytes());
        buf.extend_from_slice(&first.to_le_bytes());
        buf.extend_from_slice(&last.to_le_bytes());
        buf.extend_from_slice(payload);
        let written = self
            .file
            .write_all(&buf)
            .and_then(|()| self.file.sync_data());
        if let Err(e) = written {
            // A full disk takes part of a frame: cut it off, so that the frames appended
            // once there is room again are not behind a torn one, where reading stops.
            let _ = self.file.set_len(self.len);
            return Err(e);
        }
        self.len += buf.len() as u64;
        Ok(())
    }

    /// Bytes in the file.
    pub fn len(&self) -> u64 {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// Bytes a frame of `payload` takes on disk.
pub fn frame_size(payload: &[u8]) -> u64 {
    (FRAME_HEADER + payload.len()) as u64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_survive_and_a_torn_tail_is_cut() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("log");
        let mut w = FrameWriter::open(&path).unwrap();
        w.append(0, 9, b"first batch").unwrap();
        w.append(10, 19, b"second").unwrap();
        drop(w);
        let whole = std::fs::metadata(&path).unwrap().len();
        // A crash in the middle of the third frame.
        let mut f = OpenOptions::new().append(true).open(&path).unwrap();
        f.write_all(&[7, 0, 0, 0, 1, 2, 3]).unwrap();
        drop(f);
        let (frames, dropped) = read_all(&path).unwrap();
        assert_eq!(dropped, 7);
        assert_eq!(frames.len(), 2);
        assert_eq!((frames[1].first, frames[1].last), (10, 19));
        assert_eq!(frames[1].payload, b"second");
        assert_eq!(std::fs::metadata(&path).unwrap().len(), whole);
        // A flipped byte ends the readable part there.
        let mut bytes = std::fs::read(&path).unwrap();
        let n = bytes.len();
        bytes[n - 2] ^= 0xff;
        std::fs::write(&path, &bytes).unwrap();
        let (frames, _) = read_all(&path).unwrap();
        assert_eq!(frames.len(), 1);
    }
}
