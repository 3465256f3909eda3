//! The VESC commands the car uses and the replies it reads, as the firmware encodes them:
//! big-endian fixed point (value x scale as an integer), or IEEE floats for the IMU.

/// Command ids (the first payload byte).
pub mod id {
    pub const FW_VERSION: u8 = 0;
    pub const GET_VALUES: u8 = 4;
    pub const SET_CURRENT_BRAKE: u8 = 7;
    pub const SET_RPM: u8 = 8;
    pub const SET_SERVO_POS: u8 = 12;
    pub const ALIVE: u8 = 30;
    pub const GET_VALUES_SELECTIVE: u8 = 50;
    pub const GET_IMU_DATA: u8 = 65;
}

/// GET_VALUES_SELECTIVE fields, by bit: (name, bytes). The firmware appends the fields of
/// the set bits in this order.
const VALUE_FIELDS: [(&str, usize); 22] = [
    ("temp_fet", 2),
    ("temp_motor", 2),
    ("current_motor", 4),
    ("current_in", 4),
    ("id", 4),
    ("iq", 4),
    ("duty", 2),
    ("erpm", 4),
    ("v_in", 2),
    ("amp_hours", 4),
    ("amp_hours_charged", 4),
    ("watt_hours", 4),
    ("watt_hours_charged", 4),
    ("tachometer", 4),
    ("tachometer_abs", 4),
    ("fault", 1),
    ("pid_pos", 4),
    ("controller_id", 1),
    ("temp_mos", 6),
    ("vd", 4),
    ("vq", 4),
    ("status", 1),
];
const BIT_ERPM: u32 = 7;
const BIT_V_IN: u32 = 8;
const BIT_TACHOMETER: u32 = 13;
const BIT_FAULT: u32 = 15;

/// The values the driver polls: electrical RPM, input voltage, tachometer, fault code.
pub const VALUES_MASK: u32 =
    (1 << BIT_ERPM) | (1 << BIT_V_IN) | (1 << BIT_TACHOMETER) | (1 << BIT_FAULT);
/// The IMU fields the driver asks for: roll, pitch, yaw, accelerometer, gyro (bits 0-8).
pub const IMU_MASK: u16 = 0x01FF;

/// Why a payload could not be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ProtocolError {
    #[error("empty payload")]
    Empty,
    #[error("command {id}: payload of {got} bytes, expected {expected}")]
    Length { id: u8, got: usize, expected: usize },
    #[error("GET_VALUES_SELECTIVE mask {0:#010x} has bits this driver does not know")]
    UnknownValueBits(u32),
    #[error("command {0} is not one this driver sends")]
    UnknownCommand(u8),
}

/// What the driver sends.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Request {
    FwVersion,
    /// GET_VALUES_SELECTIVE with this mask.
    GetValues(u32),
    /// GET_IMU_DATA with this mask.
    GetImu(u16),
    /// Speed control, electrical RPM.
    SetRpm(i32),
    /// Servo position, 0..1.
    SetServoPos(f64),
    /// Brake current, A.
    SetCurrentBrake(f64),
    /// Keeps the firmware's command timeout from firing.
    Alive,
}

fn exact(p: &[u8], expected: usize) -> Result<(), ProtocolError> {
    if p.len() == expected {
        Ok(())
    } else {
        Err(ProtocolError::Length {
            id: p[0],
            got: p.len(),
            expected,
        })
    }
}

fn i32_at(p: &[u8], at: usize) -> i32 {
    i32::from_be_bytes([p[at], p[at + 1], p[at + 2], p[at + 3]])
}

fn i16_at(p: &[u8], at: usize) -> i16 {
    i16::from_be_bytes([p[at], p[at + 1]])
}

fn u32_at(p: &[u8], at: usize) -> u32 {
    u32::from_be_bytes([p[at], p[at + 1], p[at + 2], p[at + 3]])
}

impl Request {
    /// The payload, command id first.
    pub fn payload(&self) -> Vec<u8> {
        let mut p = Vec::with_capacity(5);
        match *self {
            Request::FwVersion => p.push(id::FW_VERSION),
            Request::GetValues(mask) => {
                p.push(id::GET_VALUES_SELECTIVE);
                p.extend_from_slice(&mask.to_be_bytes());
            }
            Request::GetImu(mask) => {
                p.push(id::GET_IMU_DATA);
                p.extend_from_slice(&mask.to_be_bytes());
            }
            Request::SetRpm(erpm) => {
                p.push(id::SET_RPM);
                p.extend_from_slice(&erpm.to_be_bytes());
            }
            Request::SetServoPos(pos) => {
                p.push(id::SET_SERVO_POS);
                let v = (pos.clamp(0.0, 1.0) * 1000.0).round() as i16;
                p.extend_from_slice(&v.to_be_bytes());
            }
            Request::SetCurrentBrake(amps) => {
                p.push(id::SET_CURRENT_BRAKE);
                let ma = (amps * 1000.0).round() as i32;
                p.extend_from_slice(&ma.to_be_bytes());
            }
            Request::Alive => p.push(id::ALIVE),
        }
        p
    }

    /// Reads a request as the firmware does (device fakes use this).
    pub fn parse(p: &[u8]) -> Result<Request, ProtocolError> {
        let Some(&command) = p.first() else {
            return Err(ProtocolError::Empty);
        };
        Ok(match command {
            id::FW_VERSION => {
                exact(p, 1)?;
                Request::FwVersion
            }
            id::GET_VALUES_SELECTIVE => {
                exact(p, 5)?;
                Request::GetValues(u32_at(p, 1))
            }
            id::GET_IMU_DATA => {
                exact(p, 3)?;
                Request::GetImu(u16::from_be_bytes([p[1], p[2]]))
            }
            id::SET_RPM => {
                exact(p, 5)?;
                Request::SetRpm(i32_at(p, 1))
            }
            id::SET_SERVO_POS => {
                exact(p, 3)?;
                Request::SetServoPos(f64::from(i16_at(p, 1)) / 1000.0)
            }
            id::SET_CURRENT_BRAKE => {
                exact(p, 5)?;
                Request::SetCurrentBrake(f64::from(i32_at(p, 1)) / 1000.0)
            }
            id::ALIVE => {
                exact(p, 1)?;
                Request::Alive
            }
            other => return Err(ProtocolError::UnknownCommand(other)),
        })
    }
}

/// COMM_FW_VERSION's reply.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FwVersion {
    pub major: u8,
    pub minor: u8,
    /// The hardware name, e.g. "60" or "410".
    pub hw_name: String,
}

impl std::fmt::Display for FwVersion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}.{:02}", self.major, self.minor)
    }
}

/// The polled values.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Values {
    /// Electrical RPM (signed: negative in reverse).
    pub erpm: f64,
    /// Battery voltage, V.
    pub v_in: f64,
    /// Motor position counter (electrical steps x 6).
    pub tachometer: i32,
    /// The firmware's fault code (0: none).
    pub fault: u8,
}

/// One IMU reading: the VESC reports acceleration in g and rates in degrees per second.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ImuData {
    /// Roll, pitch, yaw, rad.
    pub rpy: [f64; 3],
    /// Acceleration, g.
    pub accel_g: [f64; 3],
    /// Angular rate, deg/s.
    pub gyro_dps: [f64; 3],
}

/// What the driver reads.
#[derive(Debug, Clone, PartialEq)]
pub enum Reply {
    FwVersion(FwVersion),
    Values(Values),
    Imu(ImuData),
    /// A reply the driver does not use (its command id).
    Other(u8),
}

impl Reply {
    /// Reads a reply payload.
    pub fn parse(p: &[u8]) -> Result<Reply, ProtocolError> {
        let Some(&command) = p.first() else {
            return Err(ProtocolError::Empty);
        };
        let short = |expected: usize| ProtocolError::Length {
            id: command,
            got: p.len(),
            expected,
        };
        Ok(match command {
            id::FW_VERSION => {
                if p.len() < 3 {
                    return Err(short(3));
                }
                let name = &p[3..];
                let end = name.iter().position(|&b| b == 0).unwrap_or(name.len());
                Reply::FwVersion(FwVersion {
                    major: p[1],
                    minor: p[2],
                    hw_name: String::from_utf8_lossy(&name[..end]).into_owned(),
                })
            }
            id::GET_VALUES_SELECTIVE => {
                if p.len() < 5 {
                    return Err(short(5));
                }
                let mask = u32_at(p, 1);
                if mask >> VALUE_FIELDS.len() != 0 {
                    return Err(ProtocolError::UnknownValueBits(mask));
                }
                let expected = 5 + values_len(mask);
                if p.len() < expected {
                    return Err(short(expected));
                }
                let mut v = Values::default();
                let mut at = 5;
                for (bit, (_, size)) in VALUE_FIELDS.iter().enumerate() {
                    if mask & (1 << bit) == 0 {
                        continue;
                    }
                    match bit as u32 {
                        BIT_ERPM => v.erpm = f64::from(i32_at(p, at)),
                        BIT_V_IN => v.v_in = f64::from(i16_at(p, at)) / 10.0,
                        BIT_TACHOMETER => v.tachometer = i32_at(p, at),
                        BIT_FAULT => v.fault = p[at],
                        _ => {}
                    }
                    at += size;
                }
                Reply::Values(v)
            }
            id::GET_IMU_DATA => {
                if p.len() < 3 {
                    return Err(short(3));
                }
                let mask = u16::from_be_bytes([p[1], p[2]]);
                let expected = 3 + 4 * mask.count_ones() as usize;
                if p.len() < expected {
                    return Err(short(expected));
                }
                let mut fields = [0.0f64; 16];
                let mut at = 3;
                for (bit, field) in fields.iter_mut().enumerate() {
                    if mask & (1 << bit) != 0 {
                        *field = f64::from(f32::from_bits(u32_at(p, at)));
                        at += 4;
                    }
                }
                Reply::Imu(ImuData {
                    rpy: [fields[0], fields[1], fields[2]],
                    accel_g: [fields[3], fields[4], fields[5]],
                    gyro_dps: [fields[6], fields[7], fields[8]],
                })
            }
            other => Reply::Other(other),
        })
    }
}

fn values_len(mask: u32) -> usize {
    VALUE_FIELDS
        .iter()
        .enumerate()
        .filter(|(bit, _)| mask & (1 << bit) != 0)
        .map(|(_, (_, size))| size)
        .sum()
}

/// The firmware's side of the replies, for device fakes.
pub mod firmware {
    use super::*;

    /// COMM_FW_VERSION's reply: major, minor, hardware name, a 12-byte UUID, pairing flag.
    pub fn fw_version(v: &FwVersion) -> Vec<u8> {
        let mut p = vec![id::FW_VERSION, v.major, v.minor];
        p.extend_from_slice(v.hw_name.as_bytes());
        p.push(0);
        p.extend_from_slice(&[0x5A; 12]);
        p.push(0);
        p
    }

    /// GET_VALUES_SELECTIVE's reply for `mask`: fields this crate does not model are zero.
    pub fn values(v: &Values, mask: u32) -> Result<Vec<u8>, ProtocolError> {
        if mask >> VALUE_FIELDS.len() != 0 {
            return Err(ProtocolError::UnknownValueBits(mask));
        }
        let mut p = vec![id::GET_VALUES_SELECTIVE];
        p.extend_from_slice(&mask.to_be_bytes());
        for (bit, (_, size)) in VALUE_FIELDS.iter().enumerate() {
            if mask & (1 << bit) == 0 {
                continue;
            }
            match bit as u32 {
                BIT_ERPM => p.extend_from_slice(&(v.erpm.round() as i32).to_be_bytes()),
                BIT_V_IN => p.extend_from_slice(&((v.v_in * 10.0).round() as i16).to_be_bytes()),
                BIT_TACHOMETER => p.extend_from_slice(&v.tachometer.to_be_bytes()),
                BIT_FAULT => p.push(v.fault),
                _ => p.extend(std::iter::repeat_n(0, *size)),
            }
        }
        Ok(p)
    }

    /// GET_IMU_DATA's reply for `mask`: orientation, acceleration, rates; magnetometer and
    /// quaternion fields zero.
    pub fn imu(d: &ImuData, mask: u16) -> Vec<u8> {
        let mut fields = [0.0f64; 16];
        fields[..3].copy_from_slice(&d.rpy);
        fields[3..6].copy_from_slice(&d.accel_g);
        fields[6..9].copy_from_slice(&d.gyro_dps);
        let mut p = vec![id::GET_IMU_DATA];
        p.extend_from_slice(&mask.to_be_bytes());
        for (bit, f) in fields.iter().enumerate() {
            if mask & (1 << bit) != 0 {
                p.extend_from_slice(&(*f as f32).to_bits().to_be_bytes());
            }
        }
        p
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_have_the_firmware_layout() {
        assert_eq!(Request::SetRpm(4200).payload(), [8, 0, 0, 0x10, 0x68]);
        assert_eq!(Request::SetRpm(-1).payload(), [8, 0xFF, 0xFF, 0xFF, 0xFF]);
        assert_eq!(Request::SetServoPos(0.42).payload(), [12, 0x01, 0xA4]);
        assert_eq!(Request::SetServoPos(1.7).payload(), [12, 0x03, 0xE8]);
        assert_eq!(
            Request::SetCurrentBrake(20.0).payload(),
            [7, 0, 0, 0x4E, 0x20]
        );
        assert_eq!(
            Request::GetValues(VALUES_MASK).payload(),
            [50, 0x00, 0x00, 0xA1, 0x80]
        );
        assert_eq!(Request::GetImu(IMU_MASK).payload(), [65, 0x01, 0xFF]);
        for r in [
            Request::FwVersion,
            Request::GetValues(VALUES_MASK),
            Request::GetImu(IMU_MASK),
            Request::SetRpm(-3000),
            Request::SetServoPos(0.5),
            Request::SetCurrentBrake(12.5),
            Request::Alive,
        ] {
            assert_eq!(Request::parse(&r.payload()).unwrap(), r);
        }
    }

    #[test]
    fn values_are_read_for_any_mask() {
        let v = Values {
            erpm: -4200.0,
            v_in: 12.3,
            tachometer: 123_456,
            fault: 0,
        };
        for mask in [VALUES_MASK, 0x003F_FFFF, VALUES_MASK | 1 | (1 << 18)] {
            let p = firmware::values(&v, mask).unwrap();
            assert_eq!(
                Reply::parse(&p).unwrap(),
                Reply::Values(v),
                "mask {mask:#x}"
            );
        }
        // The erpm sits after the 2+2+4+4+4+4+2 bytes of the fields before it.
        let all = firmware::values(&v, 0x003F_FFFF).unwrap();
        assert_eq!(&all[5 + 22..5 + 26], &(-4200i32).to_be_bytes());
    }

    #[test]
    fn short_or_unknown_replies_are_errors() {
        let p = firmware::values(&Values::default(), VALUES_MASK).unwrap();
        assert!(matches!(
            Reply::parse(&p[..p.len() - 1]),
            Err(ProtocolError::Length { .. })
        ));
        assert!(Reply::parse(&[50, 0x80, 0, 0, 0]).is_err());
        assert!(Reply::parse(&[]).is_err());
        assert!(Reply::parse(&[0, 6]).is_err());
        assert_eq!(Reply::parse(&[99, 1, 2]).unwrap(), Reply::Other(99));
        assert!(Request::parse(&[8, 0, 0]).is_err());
        assert!(Request::parse(&[200]).is_err());
    }

    #[test]
    fn fw_version_and_imu_round_trip() {
        let v = FwVersion {
            major: 6,
            minor: 2,
            hw_name: "60".into(),
        };
        assert_eq!(
            Reply::parse(&firmware::fw_version(&v)).unwrap(),
            Reply::FwVersion(v.clone())
        );
        assert_eq!(v.to_string(), "6.02");
        let d = ImuData {
            rpy: [0.0, 0.1, -1.5],
            accel_g: [0.25, -0.5, 1.0],
            gyro_dps: [0.0, 0.0, 90.0],
        };
        match Reply::parse(&firmware::imu(&d, IMU_MASK)).unwrap() {
            Reply::Imu(got) => {
                for (a, b) in got.accel_g.iter().zip(d.accel_g) {
                    assert!((a - b).abs() < 1e-6);
                }
                assert!((got.gyro_dps[2] - 90.0).abs() < 1e-5);
                assert!((got.rpy[2] + 1.5).abs() < 1e-6);
            }
            other => panic!("{other:?}"),
        }
    }
}
