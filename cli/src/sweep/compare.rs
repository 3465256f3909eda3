//! Two sweeps side by side, with a rank test stratified by track: is the second one's
//! figure lower (better) than the first's, more than the seeds' spread explains?

use std::collections::BTreeMap;

use anyhow::{Result, bail};

use super::summary::{Sweep, TrackFigures, by_track, method_words, secs};

/// Midranks of `pooled` values, doubled so that ties stay integers (ties share the mean of
/// their ranks; infinite values, no lap, tie with each other).
fn doubled_midranks(pooled: &[f64]) -> Vec<i64> {
    let mut order: Vec<usize> = (0..pooled.len()).collect();
    order.sort_by(|&a, &b| pooled[a].total_cmp(&pooled[b]));
    let mut ranks = vec![0i64; pooled.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i;
        while j + 1 < order.len() && pooled[order[j + 1]] == pooled[order[i]] {
            j += 1;
        }
        // Ranks i+1..=j+1, mean (i + j + 2) / 2, doubled.
        for &k in &order[i..=j] {
            ranks[k] = (i + j + 2) as i64;
        }
        i = j + 1;
    }
    ranks
}

/// The distribution of the sum of `k` of `ranks` chosen at random (all subsets equally
/// likely), as counts per sum over the number of subsets.
fn subset_sums(ranks: &[i64], k: usize) -> BTreeMap<i64, f64> {
    // counts[j][s]: subsets of size j with sum s among the ranks seen so far.
    let mut counts: Vec<BTreeMap<i64, f64>> = vec![BTreeMap::new(); k + 1];
    counts[0].insert(0, 1.0);
    for &r in ranks {
        for j in (1..=k).rev() {
            let add: Vec<(i64, f64)> = counts[j - 1].iter().map(|(s, c)| (s + r, *c)).collect();
            for (s, c) in add {
                *counts[j].entry(s).or_insert(0.0) += c;
            }
        }
    }
    let total: f64 = counts[k].values().sum();
    counts[k].iter().map(|(s, c)| (*s, c / total)).collect()
}

fn convolve(a: &BTreeMap<i64, f64>, b: &BTreeMap<i64, f64>) -> BTreeMap<i64, f64> {
    let mut out = BTreeMap::new();
    for (sa, pa) in a {
        for (sb, pb) in b {
            *out.entry(sa + sb).or_insert(0.0) += pa * pb;
        }
    }
    out
}

/// One-sided p-values of the stratified rank-sum test (van Elteren's statistic with equal
/// weights, exact under the null that within each stratum the labels are exchangeable):
/// (p that the second group is lower, p that it is higher). Each stratum is (first, second).
pub fn stratified_rank_test(strata: &[(Vec<f64>, Vec<f64>)]) -> (f64, f64) {
    let mut null = BTreeMap::from([(0i64, 1.0)]);
    let mut observed = 0i64;
    for (first, second) in strata {
        if first.is_empty() || second.is_empty() {
            continue;
        }
        let pooled: Vec<f64> = first.iter().chain(second).copied().collect();
        let ranks = doubled_midranks(&pooled);
        observed += ranks[first.len()..].iter().sum::<i64>();
        null = convolve(&null, &subset_sums(&ranks, second.len()));
    }
    let lower: f64 = null.range(..=observed).map(|(_, p)| p).sum();
    let higher: f64 = null.range(observed..).map(|(_, p)| p).sum();
    (lower.min(1.0), higher.min(1.0))
}

/// The comparison as markdown: medians per track before and after, and the test over
/// tracks for each figure.
pub fn compare(before: &Sweep, after: &Sweep, names: (&str, &str)) -> Result<String> {
    let a = by_track(before);
    let b = by_track(after);
    let pairs: Vec<(&TrackFigures, &TrackFigures)> = a
        .iter()
        .filter_map(|x| b.iter().find(|y| y.track == x.track).map(|y| (x, y)))
        .collect();
    if pairs.is_empty() {
        bail!("the two sweeps share no track");
    }
    let (n0, n1) = names;
    let mut t = format!(
        "{n0}: {}; {n1}: {}\n\n| track | seeds | lapped | T2F median (s) | best median (s) | median of last 5 (s) | collisions in last 5, median |\n\
         | --- | --- | --- | --- | --- | --- | --- |\n",
        method_words(&before.file),
        method_words(&after.file),
    );
    let m = TrackFigures::median;
    for (x, y) in &pairs {
        t += &format!(
            "| {} | {} / {} | {} / {} | {} / {} | {} / {} | {} / {} | {} / {} |\n",
            x.track,
            x.seeds,
            y.seeds,
            x.lapped,
            y.lapped,
            secs(m(&x.t2f)),
            secs(m(&y.t2f)),
            secs(m(&x.best)),
            secs(m(&y.best)),
            secs(m(&x.last5)),
            secs(m(&y.last5)),
            secs(m(&x.collisions_last5)),
            secs(m(&y.collisions_last5)),
        );
    }
    t += &format!(
        "\nRank-sum test stratified by track ({} tracks; exact, one-sided; a run with no lap \
         ranks last):\n\n| figure | p ({n1} lower) | p ({n1} higher) |\n| --- | --- | --- |\n",
        pairs.len()
    );
    type Pick = fn(&TrackFigures) -> &Vec<f64>;
    let figures: [(&str, Pick); 5] = [
        ("time to first lap", |f| &f.t2f),
        ("collisions before the first lap", |f| &f.collisions_first),
        ("best lap", |f| &f.best),
        ("median of last 5 laps", |f| &f.last5),
        ("collisions in last 5 laps", |f| &f.collisions_last5),
    ];
    for (name, pick) in figures {
        let strata: Vec<(Vec<f64>, Vec<f64>)> = pairs
            .iter()
            .map(|(x, y)| (pick(x).clone(), pick(y).clone()))
            .collect();
        let (lower, higher) = stratified_rank_test(&strata);
        let p = |p: f64| {
            if p < 1e-3 {
                format!("{p:.1e}")
            } else {
                format!("{p:.3}")
            }
        };
        t += &format!("| {name} | {} | {} |\n", p(lower), p(higher));
    }
    Ok(t)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn midranks_share_ties() {
        assert_eq!(doubled_midranks(&[3.0, 1.0, 3.0, 2.0]), vec![7, 2, 7, 4]);
        let inf = f64::INFINITY;
        assert_eq!(doubled_midranks(&[inf, 1.0, inf]), vec![5, 2, 5]);
    }

    #[test]
    fn separated_groups_give_the_smallest_p_and_identical_ones_none() {
        // 5 against 5, all of the second lower: 1 / C(10, 5).
        let first = vec![10.0, 11.0, 12.0, 13.0, 14.0];
        let second = vec![1.0, 2.0, 3.0, 4.0, 5.0];
        let (lower, higher) = stratified_rank_test(&[(first.clone(), second.clone())]);
        assert!((lower - 1.0 / 252.0).abs() < 1e-12, "{lower}");
        assert!((higher - 1.0).abs() < 1e-12);
        // Two such strata: 1 / 252^2.
        let (lower, _) = stratified_rank_test(&[
            (first.clone(), second.clone()),
            (first.clone(), second.clone()),
        ]);
        assert!((lower - 1.0 / 63504.0).abs() < 1e-12, "{lower}");
        // Identical groups: no evidence either way.
        let (lower, higher) = stratified_rank_test(&[(first.clone(), first.clone())]);
        assert!(lower > 0.5 && higher > 0.5, "{lower} {higher}");
    }

    #[test]
    fn the_mann_whitney_tail_matches_a_hand_count() {
        // First {1, 4}, second {2, 3}: rank sums of the second over all 6 splits of ranks
        // 1..4 into 2: 3,4,5,5,6,7; observed 5 -> P(<= 5) = 4/6, P(>= 5) = 4/6.
        let (lower, higher) = stratified_rank_test(&[(vec![1.0, 4.0], vec![2.0, 3.0])]);
        assert!((lower - 4.0 / 6.0).abs() < 1e-12, "{lower}");
        assert!((higher - 4.0 / 6.0).abs() < 1e-12, "{higher}");
    }
}
