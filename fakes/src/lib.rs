//! fastrlap-fakes: devices of the car played on pseudo-terminals, each decoding what the
//! driver sends and answering as the device does, so the drivers under test are the ones
//! that run on the car. A fake sits behind a stable path (a symlink, as udev's
//! `/dev/serial/by-id/...`), so it can vanish and come back like an unplugged device.

pub mod gps;
pub mod vesc;

pub use gps::FakeGps;
pub use vesc::{FakeVesc, FakeVescLog, Trouble};
