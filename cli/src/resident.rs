//! A process's resident memory and open descriptors, read from /proc, and the trend of a
//! series of them: what the soak samples of each service and `bench actor-swap` of itself.

use serde::Serialize;

/// A process's resident memory, KiB: in all, and of it the anonymous pages (its heap: where
/// a leak shows) and the shared ones (the bus's segments, a fixed size, resident as they
/// are touched); the rest are mapped files (its code).
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Resident {
    pub rss_kib: u64,
    pub anon_kib: u64,
    pub shmem_kib: u64,
}

/// A process's resident memory and open descriptors, from /proc.
pub fn sample(pid: u32) -> Option<(Resident, u64)> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let field = |name: &str| -> Option<u64> {
        status
            .lines()
            .find_map(|l| l.strip_prefix(name))?
            .trim()
            .trim_end_matches("kB")
            .trim()
            .parse()
            .ok()
    };
    let memory = Resident {
        rss_kib: field("VmRSS:")?,
        anon_kib: field("RssAnon:")?,
        shmem_kib: field("RssShmem:")?,
    };
    let fds = std::fs::read_dir(format!("/proc/{pid}/fd")).ok()?.count() as u64;
    Some((memory, fds))
}

/// The Theil-Sen slope of (x, y) points: the median of the slopes between pairs, over at
/// most 400 of them (evenly spaced), 0 where there is no pair.
pub fn theil_sen(points: &[(f64, f64)]) -> f64 {
    const MOST: usize = 400;
    let step = points.len().div_ceil(MOST).max(1);
    let points: Vec<(f64, f64)> = points.iter().step_by(step).copied().collect();
    let mut slopes: Vec<f64> = Vec::with_capacity(points.len() * points.len() / 2);
    for (i, a) in points.iter().enumerate() {
        for b in &points[i + 1..] {
            if b.0 > a.0 {
                slopes.push((b.1 - a.1) / (b.0 - a.0));
            }
        }
    }
    if slopes.is_empty() {
        return 0.0;
    }
    let mid = slopes.len() / 2;
    let (_, median, _) = slopes.select_nth_unstable_by(mid, f64::total_cmp);
    *median
}
