//! Append-only files of checksummed frames: the car's spool and the trainer's step store.
//! A crash can leave a torn last frame; reading stops there and the file is cut back to
//! its last whole frame, so everything written before survives.

use std::fs::{File, OpenOptions};
use std::io::{self, BufReader, Read, Write};
use std::os::unix::fs::FileExt;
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

/// Where a whole frame lies in its file, so that it can be read back alone.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameAt {
    pub first: u64,
    pub last: u64,
    /// Bytes from the start of the file to the frame's header.
    pub offset: u64,
    /// The payload's length.
    pub len: u32,
}

impl FrameAt {
    /// Bytes the frame takes on disk.
    pub fn size(&self) -> u64 {
        (FRAME_HEADER + self.len as usize) as u64
    }
}

/// The header's fields: payload length, checksum, first and last.
fn parse_header(h: &[u8; FRAME_HEADER]) -> (u32, u32, u64, u64) {
    (
        u32::from_le_bytes(h[0..4].try_into().expect("4")),
        u32::from_le_bytes(h[4..8].try_into().expect("4")),
        u64::from_le_bytes(h[8..16].try_into().expect("8")),
        u64::from_le_bytes(h[16..24].try_into().expect("8")),
    )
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
    let dropped = cut_to(path, bytes.len() as u64, whole as u64)?;
    Ok((frames, dropped))
}

/// Cuts a torn tail off: the file is `len` bytes of which the first `whole` are whole frames.
fn cut_to(path: &Path, len: u64, whole: u64) -> io::Result<u64> {
    if len > whole {
        OpenOptions::new().write(true).open(path)?.set_len(whole)?;
    }
    Ok(len - whole)
}

/// Where each whole frame of `path` lies, read one frame at a time so that a file far
/// larger than what should be held in memory can be indexed; a torn or corrupt tail is
/// cut off as by [`read_all`].
pub fn index(path: &Path) -> io::Result<(Vec<FrameAt>, u64)> {
    let file = File::open(path)?;
    let len = file.metadata()?.len();
    let mut reader = BufReader::new(file);
    let mut frames = Vec::new();
    let mut payload = Vec::new();
    let mut at = 0u64;
    let mut header = [0u8; FRAME_HEADER];
    while len - at >= FRAME_HEADER as u64 {
        reader.read_exact(&mut header)?;
        let (size, sum, first, last) = parse_header(&header);
        if len - at - (FRAME_HEADER as u64) < u64::from(size) {
            break;
        }
        payload.resize(size as usize, 0);
        reader.read_exact(&mut payload)?;
        if crc(first, last, &payload) != sum {
            break;
        }
        let frame = FrameAt {
            first,
            last,
            offset: at,
            len: size,
        };
        at += frame.size();
        frames.push(frame);
    }
    let dropped = cut_to(path, len, at)?;
    Ok((frames, dropped))
}

/// The payload of the frame at `frame` in `path`, checked against its header and checksum.
pub fn read_at(path: &Path, frame: &FrameAt) -> io::Result<Vec<u8>> {
    let file = File::open(path)?;
    let mut header = [0u8; FRAME_HEADER];
    file.read_exact_at(&mut header, frame.offset)?;
    let (size, sum, first, last) = parse_header(&header);
    let not_there = || {
        io::Error::new(
            io::ErrorKind::InvalidData,
            format!(
                "{}: the frame of steps {}..={} at byte {} is not what was written there",
                path.display(),
                frame.first,
                frame.last,
                frame.offset
            ),
        )
    };
    // Checked before the payload is read: a wrong header must not size an allocation.
    if (size, first, last) != (frame.len, frame.first, frame.last) {
        return Err(not_there());
    }
    let mut payload = vec![0u8; size as usize];
    file.read_exact_at(&mut payload, frame.offset + FRAME_HEADER as u64)?;
    if crc(first, last, &payload) != sum {
        return Err(not_there());
    }
    Ok(payload)
}

/// The whole frames at the start of `bytes`, and how many bytes they take: reading stops
/// at the first torn or corrupt frame.
pub fn split(bytes: &[u8]) -> (Vec<Frame>, usize) {
    let mut frames = Vec::new();
    let mut at = 0;
    while bytes.len() - at >= FRAME_HEADER {
        let h = bytes[at..at + FRAME_HEADER].try_into().expect("header");
        let (len, sum, first, last) = parse_header(h);
        let start = at + FRAME_HEADER;
        let Some(payload) = bytes.get(start..start.saturating_add(len as usize)) else {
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
        at = start + len as usize;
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

    /// Appends a frame and returns where it lies.
    pub fn append(&mut self, first: u64, last: u64, payload: &[u8]) -> io::Result<FrameAt> {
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
        let at = FrameAt {
            first,
            last,
            offset: self.len,
            len,
        };
        self.len += buf.len() as u64;
        Ok(at)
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

    #[test]
    fn an_index_finds_each_frame_and_reads_it_back_alone() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("log");
        let mut w = FrameWriter::open(&path).unwrap();
        let written: Vec<FrameAt> = (0..4u64)
            .map(|b| {
                w.append(b * 10, b * 10 + 9, &vec![b as u8; 50 + b as usize])
                    .unwrap()
            })
            .collect();
        drop(w);
        let mut f = OpenOptions::new().append(true).open(&path).unwrap();
        f.write_all(&[9, 0, 0]).unwrap();
        drop(f);
        let (index, dropped) = index(&path).unwrap();
        assert_eq!(dropped, 3);
        assert_eq!(index, written);
        let (frames, _) = read_all(&path).unwrap();
        for (at, frame) in index.iter().zip(&frames) {
            assert_eq!(read_at(&path, at).unwrap(), frame.payload);
        }
        // A frame that was overwritten is refused, not returned.
        let mut bytes = std::fs::read(&path).unwrap();
        bytes[index[2].offset as usize + FRAME_HEADER] ^= 0xff;
        std::fs::write(&path, &bytes).unwrap();
        let e = read_at(&path, &index[2]).unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::InvalidData);
        assert!(e.to_string().contains("steps 20..=29"), "{e}");
        let mut moved = index[1];
        moved.offset += 1;
        assert!(read_at(&path, &moved).is_err());
    }
}
