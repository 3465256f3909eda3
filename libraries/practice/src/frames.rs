//! The frame stack: the last three camera frames as the encoder's input, on the car (the
//! encoder service) and off it (the demo buffer, pre-training, experiments) alike.

use fastrlap_core::messages::{FRAME_BYTES, FRAME_SIZE, Stamp};

/// Frames per observation.
pub const STACK: usize = 3;
const PLANE: usize = FRAME_SIZE * FRAME_SIZE;
const FRAME_FLOATS: usize = 3 * PLANE;

/// The last three frames as CHW floats in [0, 1], in a ring.
#[derive(Debug, Clone)]
pub struct FrameStack {
    slots: Vec<f32>,
    /// Frames held (at most `STACK`).
    held: usize,
    /// Slot the next frame goes into.
    next: usize,
    last: Option<Stamp>,
}

impl Default for FrameStack {
    fn default() -> Self {
        FrameStack {
            slots: vec![0.0; STACK * FRAME_FLOATS],
            held: 0,
            next: 0,
            last: None,
        }
    }
}

impl FrameStack {
    /// Adds a frame (RGB, row-major) captured with `stamp`. A frame that does not follow
    /// the last one (dropped frames, or a restarted camera: another publisher instance)
    /// starts the stack afresh, so a stack never mixes frames from before and after a gap.
    pub fn push(&mut self, rgb: &[u8], stamp: Stamp) {
        assert_eq!(rgb.len(), FRAME_BYTES);
        let follows = self
            .last
            .is_some_and(|l| l.instance == stamp.instance && stamp.seq == l.seq + 1);
        if !follows {
            self.held = 0;
        }
        self.last = Some(stamp);
        let slot = &mut self.slots[self.next * FRAME_FLOATS..(self.next + 1) * FRAME_FLOATS];
        let (r, rest) = slot.split_at_mut(PLANE);
        let (g, b) = rest.split_at_mut(PLANE);
        for (i, px) in rgb.chunks_exact(3).enumerate() {
            r[i] = f32::from(px[0]) / 255.0;
            g[i] = f32::from(px[1]) / 255.0;
            b[i] = f32::from(px[2]) / 255.0;
        }
        self.next = (self.next + 1) % STACK;
        self.held = (self.held + 1).min(STACK);
    }

    /// Writes the encoder input [9, 128, 128], oldest frame first; until three frames
    /// have arrived the oldest one stands in for the missing ones.
    pub fn write_input(&self, out: &mut [f32]) {
        assert_eq!(out.len(), STACK * FRAME_FLOATS);
        assert!(self.held > 0, "no frame yet");
        let newest = (self.next + STACK - 1) % STACK;
        for (k, dest) in out.chunks_exact_mut(FRAME_FLOATS).enumerate() {
            // k = 0 is the oldest of the three.
            let back = (STACK - 1 - k).min(self.held - 1);
            let slot = (newest + STACK - back) % STACK;
            dest.copy_from_slice(&self.slots[slot * FRAME_FLOATS..(slot + 1) * FRAME_FLOATS]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(seq: u64) -> Stamp {
        Stamp {
            seq,
            capture_ns: 0,
            instance: 7,
        }
    }

    fn frame(v: u8) -> Vec<u8> {
        vec![v; FRAME_BYTES]
    }

    fn first_of_each(stack: &FrameStack) -> [f32; 3] {
        let mut input = vec![0.0; STACK * FRAME_FLOATS];
        stack.write_input(&mut input);
        [0, 1, 2].map(|k| input[k * FRAME_FLOATS])
    }

    #[test]
    fn stack_is_oldest_first_and_pads_with_the_oldest() {
        let mut s = FrameStack::default();
        s.push(&frame(10), at(0));
        assert_eq!(first_of_each(&s), [10.0 / 255.0; 3]);
        s.push(&frame(20), at(1));
        assert_eq!(
            first_of_each(&s),
            [10.0 / 255.0, 10.0 / 255.0, 20.0 / 255.0]
        );
        s.push(&frame(30), at(2));
        s.push(&frame(40), at(3));
        assert_eq!(
            first_of_each(&s),
            [20.0 / 255.0, 30.0 / 255.0, 40.0 / 255.0]
        );
        // A gap starts afresh.
        s.push(&frame(90), at(9));
        assert_eq!(first_of_each(&s), [90.0 / 255.0; 3]);
        s.push(&frame(91), at(10));
        // So does a restarted camera, even where its numbers seem to follow.
        s.push(
            &frame(50),
            Stamp {
                instance: 8,
                ..at(11)
            },
        );
        assert_eq!(first_of_each(&s), [50.0 / 255.0; 3]);
    }

    #[test]
    fn pixels_become_chw_planes() {
        let mut rgb = vec![0u8; FRAME_BYTES];
        rgb[0] = 255; // pixel 0 red
        rgb[3 * 5 + 1] = 51; // pixel 5 green
        let mut s = FrameStack::default();
        s.push(&rgb, at(0));
        let mut input = vec![0.0; STACK * FRAME_FLOATS];
        s.write_input(&mut input);
        let newest = &input[2 * FRAME_FLOATS..];
        assert_eq!(newest[0], 1.0);
        assert_eq!(newest[PLANE + 5], 0.2);
        assert_eq!(newest[2 * PLANE], 0.0);
    }
}
