//! A local east-north-up tangent plane: metres from an anchor, accurate to centimetres over
//! the few hundred metres of a course.

/// WGS84 semi-major axis, m, and first eccentricity squared.
const A: f64 = 6_378_137.0;
const E2: f64 = 6.694_379_990_14e-3;

/// The origin of the local frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Anchor {
    lat0: f64,
    lon0: f64,
    /// Metres per radian of latitude (meridional radius) and of longitude at the anchor.
    m: f64,
    n_cos: f64,
}

impl Anchor {
    pub fn new(lat_deg: f64, lon_deg: f64) -> Anchor {
        let lat = lat_deg.to_radians();
        let s = lat.sin();
        let w = (1.0 - E2 * s * s).sqrt();
        Anchor {
            lat0: lat_deg,
            lon0: lon_deg,
            m: A * (1.0 - E2) / (w * w * w),
            n_cos: A / w * lat.cos(),
        }
    }

    /// East and north of the anchor, m.
    pub fn to_local(&self, lat_deg: f64, lon_deg: f64) -> [f64; 2] {
        let mut dlon = lon_deg - self.lon0;
        if dlon > 180.0 {
            dlon -= 360.0;
        } else if dlon < -180.0 {
            dlon += 360.0;
        }
        [
            dlon.to_radians() * self.n_cos,
            (lat_deg - self.lat0).to_radians() * self.m,
        ]
    }

    /// The latitude and longitude of a local point (the inverse of [`Anchor::to_local`]).
    pub fn to_geodetic(&self, east: f64, north: f64) -> (f64, f64) {
        (
            self.lat0 + (north / self.m).to_degrees(),
            self.lon0 + (east / self.n_cos).to_degrees(),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_hundred_metres_is_a_hundred_metres() {
        // Near Berkeley: 1e-3 degrees of latitude is about 111 m, of longitude 88 m.
        let a = Anchor::new(37.8716, -122.2727);
        let [e, n] = a.to_local(37.8726, -122.2727);
        assert!(e.abs() < 1e-9 && (n - 111.0).abs() < 0.5, "{n}");
        let [e, _] = a.to_local(37.8716, -122.2717);
        assert!((e - 87.9).abs() < 0.5, "{e}");
        let (lat, lon) = a.to_geodetic(30.0, -40.0);
        let [e, n] = a.to_local(lat, lon);
        assert!((e - 30.0).abs() < 1e-6 && (n + 40.0).abs() < 1e-6);
    }
}
