//! NMEA 0183 as GPS receivers send it: `$TTSSS,field,...*CS\r\n`, the checksum the XOR of
//! the characters between `$` and `*`. GGA gives the position, RMC and VTG the velocity.

use crate::ParseError;

/// Longest line kept; NMEA allows 82 characters, receivers' proprietary ones a little more.
const MAX_LINE: usize = 128;
const KNOT: f64 = 1852.0 / 3600.0;

/// A sentence the car uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Sentence {
    /// Position: degrees, quality (0: none, 1: GPS, 2: DGPS, 4/5: RTK), satellites, height.
    Gga {
        lat: f64,
        lon: f64,
        quality: u8,
        satellites: u8,
        alt: f64,
    },
    /// Recommended minimum: validity, position, speed over ground (m/s), course (deg from
    /// north, clockwise), absent when standing still.
    Rmc {
        valid: bool,
        lat: f64,
        lon: f64,
        speed: f64,
        course: Option<f64>,
    },
    /// Course and speed over ground.
    Vtg { speed: f64, course: Option<f64> },
    /// Anything else (GSV, GSA, proprietary ...).
    Other,
}

fn degrees(value: &str, hemisphere: &str, deg_digits: usize) -> Result<f64, ParseError> {
    if value.len() < deg_digits + 2 {
        return Err(ParseError::Malformed("coordinate"));
    }
    let d: f64 = value[..deg_digits]
        .parse()
        .map_err(|_| ParseError::Malformed("coordinate degrees"))?;
    let m: f64 = value[deg_digits..]
        .parse()
        .map_err(|_| ParseError::Malformed("coordinate minutes"))?;
    let v = d + m / 60.0;
    match hemisphere {
        "N" | "E" => Ok(v),
        "S" | "W" => Ok(-v),
        _ => Err(ParseError::Malformed("hemisphere")),
    }
}

fn number(s: &str, what: &'static str) -> Result<f64, ParseError> {
    s.parse().map_err(|_| ParseError::Malformed(what))
}

fn optional(s: &str) -> Option<f64> {
    s.parse().ok()
}

/// Reads one line (without the line end).
pub fn parse(line: &str) -> Result<Sentence, ParseError> {
    let body = line
        .strip_prefix('$')
        .ok_or(ParseError::Malformed("no $"))?;
    let (body, sum) = body
        .rsplit_once('*')
        .ok_or(ParseError::Malformed("no checksum"))?;
    let want = u8::from_str_radix(sum.trim(), 16).map_err(|_| ParseError::Checksum)?;
    if body.bytes().fold(0u8, |a, b| a ^ b) != want {
        return Err(ParseError::Checksum);
    }
    let f: Vec<&str> = body.split(',').collect();
    let kind = f[0].get(2..).unwrap_or("");
    let need = |n: usize| {
        if f.len() >= n {
            Ok(())
        } else {
            Err(ParseError::Malformed("too few fields"))
        }
    };
    Ok(match kind {
        "GGA" => {
            need(10)?;
            let quality: u8 = f[6].parse().map_err(|_| ParseError::Malformed("quality"))?;
            if quality == 0 {
                return Ok(Sentence::Gga {
                    lat: 0.0,
                    lon: 0.0,
                    quality,
                    satellites: f[7].parse().unwrap_or(0),
                    alt: 0.0,
                });
            }
            Sentence::Gga {
                lat: degrees(f[2], f[3], 2)?,
                lon: degrees(f[4], f[5], 3)?,
                quality,
                satellites: f[7]
                    .parse()
                    .map_err(|_| ParseError::Malformed("satellites"))?,
                alt: optional(f[9]).unwrap_or(0.0),
            }
        }
        "RMC" => {
            need(9)?;
            let valid = f[2] == "A";
            if !valid {
                return Ok(Sentence::Rmc {
                    valid,
                    lat: 0.0,
                    lon: 0.0,
                    speed: 0.0,
                    course: None,
                });
            }
            Sentence::Rmc {
                valid,
                lat: degrees(f[3], f[4], 2)?,
                lon: degrees(f[5], f[6], 3)?,
                speed: number(f[7], "speed")? * KNOT,
                course: optional(f[8]),
            }
        }
        "VTG" => {
            need(8)?;
            Sentence::Vtg {
                speed: number(f[7], "speed")? / 3.6,
                course: optional(f[1]),
            }
        }
        _ => Sentence::Other,
    })
}

/// The full sentence of `body` (between `$` and `*`), with its checksum and line end.
pub fn sentence(body: &str) -> String {
    let sum = body.bytes().fold(0u8, |a, b| a ^ b);
    format!("${body}*{sum:02X}\r\n")
}

fn coordinate(v: f64, deg_digits: usize, pos: char, neg: char) -> (String, char) {
    let a = v.abs();
    let d = a.trunc();
    let m = (a - d) * 60.0;
    (
        format!("{:0w$}{:08.5}", d as u32, m, w = deg_digits),
        if v < 0.0 { neg } else { pos },
    )
}

/// The receiver's side: GGA for a position (for device fakes).
pub fn gga(lat: f64, lon: f64, alt: f64, satellites: u8, time_s: f64) -> String {
    let (la, ns) = coordinate(lat, 2, 'N', 'S');
    let (lo, ew) = coordinate(lon, 3, 'E', 'W');
    sentence(&format!(
        "GNGGA,{},{la},{ns},{lo},{ew},1,{satellites:02},0.8,{alt:.1},M,0.0,M,,",
        clock(time_s)
    ))
}

/// The receiver's side: RMC for a position and velocity (m/s, course degrees).
pub fn rmc(lat: f64, lon: f64, speed: f64, course: f64, time_s: f64) -> String {
    let (la, ns) = coordinate(lat, 2, 'N', 'S');
    let (lo, ew) = coordinate(lon, 3, 'E', 'W');
    sentence(&format!(
        "GNRMC,{},A,{la},{ns},{lo},{ew},{:.3},{course:.2},161226,,,A",
        clock(time_s),
        speed / KNOT
    ))
}

fn clock(t: f64) -> String {
    let t = t.rem_euclid(86_400.0);
    let h = (t / 3600.0).floor();
    let m = ((t - h * 3600.0) / 60.0).floor();
    let s = t - h * 3600.0 - m * 60.0;
    format!("{:02}{:02}{:05.2}", h as u32, m as u32, s)
}

/// Splits a byte stream into lines, dropping overlong ones and non-text bytes.
#[derive(Debug, Default)]
pub struct Lines {
    line: Vec<u8>,
    /// Lines dropped as overlong or not text.
    pub dropped: u64,
}

impl Lines {
    /// Feeds bytes; calls `each` with every complete line.
    pub fn push(&mut self, bytes: &[u8], mut each: impl FnMut(&str)) {
        for &b in bytes {
            match b {
                b'\n' => {
                    let line = std::mem::take(&mut self.line);
                    match std::str::from_utf8(&line) {
                        Ok(text) => {
                            let text = text.trim_end_matches('\r');
                            if !text.is_empty() {
                                each(text);
                            }
                        }
                        Err(_) => self.dropped += 1,
                    }
                }
                _ if self.line.len() >= MAX_LINE => {
                    self.line.clear();
                    self.dropped += 1;
                }
                _ => self.line.push(b),
            }
        }
    }

    pub fn clear(&mut self) {
        self.line.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_textbook_sentences_parse() {
        let gga = "$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*47";
        match parse(gga).unwrap() {
            Sentence::Gga {
                lat,
                lon,
                quality,
                satellites,
                alt,
            } => {
                assert!((lat - (48.0 + 7.038 / 60.0)).abs() < 1e-9);
                assert!((lon - (11.0 + 31.0 / 60.0)).abs() < 1e-9);
                assert_eq!((quality, satellites), (1, 8));
                assert!((alt - 545.4).abs() < 1e-9);
            }
            other => panic!("{other:?}"),
        }
        let rmc = "$GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W*6A";
        match parse(rmc).unwrap() {
            Sentence::Rmc {
                valid,
                speed,
                course,
                ..
            } => {
                assert!(valid);
                assert!((speed - 22.4 * KNOT).abs() < 1e-9);
                assert_eq!(course, Some(84.4));
            }
            other => panic!("{other:?}"),
        }
        let vtg = "$GPVTG,054.7,T,034.4,M,005.5,N,010.2,K*48";
        assert_eq!(
            parse(vtg).unwrap(),
            Sentence::Vtg {
                speed: 10.2 / 3.6,
                course: Some(54.7)
            }
        );
    }

    #[test]
    fn bad_sentences_are_errors() {
        let bad = "$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*48";
        assert_eq!(parse(bad), Err(ParseError::Checksum));
        assert!(parse("GPGGA,1*00").is_err());
        assert!(parse("$GPGGA,1,2*").is_err());
        assert!(parse(&sentence("GPGGA,1,2,3")).is_err());
        assert_eq!(parse(&sentence("GPGSV,1,1,00")).unwrap(), Sentence::Other);
        assert!(parse(&sentence("GPGGA,,,,,,0,00,,,M,,M,,")).is_ok());
    }

    #[test]
    fn what_the_fake_sends_reads_back() {
        let s = gga(-33.86785, 151.20732, 58.2, 12, 45_296.5);
        assert!(s.ends_with("\r\n"));
        match parse(s.trim_end()).unwrap() {
            Sentence::Gga {
                lat,
                lon,
                satellites,
                ..
            } => {
                assert!((lat + 33.86785).abs() < 1e-6 && (lon - 151.20732).abs() < 1e-6);
                assert_eq!(satellites, 12);
            }
            other => panic!("{other:?}"),
        }
        match parse(rmc(1.5, -0.25, 2.0, 270.0, 0.0).trim_end()).unwrap() {
            Sentence::Rmc { speed, course, .. } => {
                assert!((speed - 2.0).abs() < 1e-3);
                assert_eq!(course, Some(270.0));
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn lines_survive_garbage() {
        let mut lines = Lines::default();
        let mut got = Vec::new();
        let mut bytes = vec![0xFFu8; 300];
        bytes.extend_from_slice(b"\n$GPVTG,054.7,T,034.4,M,005.5,N,010.2,K*48\r\n");
        for chunk in bytes.chunks(7) {
            lines.push(chunk, |l| got.push(l.to_string()));
        }
        assert_eq!(got, vec!["$GPVTG,054.7,T,034.4,M,005.5,N,010.2,K*48"]);
        assert!(lines.dropped >= 1);
    }
}
