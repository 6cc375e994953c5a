//! Which pairs each chosen angle measures (`pairs_per_angle`): the round's pair-measurements
//! spent where they lower the predicted noise of the BRRDF's θ_d bins most.
//!
//! Every chosen angle measures a leading part of `pairs` (select_pairs' order: the first k
//! make P well conditioned, each later one lowers the reconstruction's noise most), at least
//! `min_pairs`. A slice measured with its first j pairs brings ρ_j, Eq. 8's relative noise in its
//! bin (`Propagation` with those j pairs), taken from the nearest measured slice that measured
//! j pairs (the dense angles measure all). A bin of weight W (the truth metrics' weight of the
//! stretch of turntable angles whose slices land in it) holding n slices takes W·Σρ/n², so one
//! more pair at an angle gains W·(ρ_j − ρ_{j+1})/n². The budget (`pairs_per_angle` × angles)
//! goes one pair at a time to the largest gain, and what no pair lowers is left unspent.
//! Grazing angles, whose slices weigh a few hundred times less, end with the fewest.

use super::Coverage;

/// Each measured slice's relative noise by how many leading pairs it measured.
#[derive(Debug, Clone, PartialEq)]
pub struct PairNoise {
    /// The fewest pairs an angle measures.
    pub min: usize,
    /// The pairs an angle can measure (`pairs`' length).
    pub max: usize,
    /// The round's mean pairs per chosen angle.
    pub per_angle: usize,
    /// Per measured slice (in the order `plan` takes them): its angle and ρ_j for j = min, min + 1,
    /// … as far as it measured.
    pub by_count: Vec<(f64, Vec<f64>)>,
}

impl PairNoise {
    /// ρ_j for a new slice at `angle_deg`: the nearest measured slice's that measured j pairs.
    fn rho(&self, angle_deg: f64, j: usize) -> f64 {
        self.by_count
            .iter()
            .filter_map(|(a, rho)| rho.get(j - self.min).map(|r| (a, *r)))
            .min_by(|x, y| (x.0 - angle_deg).abs().total_cmp(&(y.0 - angle_deg).abs()))
            .map_or(0.0, |(_, r)| r)
    }
}

/// The pairs each of `chosen` measures, and the ρ it then brings: `weight(bin)` is the bin's
/// share of the squared error, `measured_in(bin)` the measured slices it holds.
pub(super) fn allocate(
    chosen: &[f64],
    noise: &PairNoise,
    coverage: &Coverage,
    weight: impl Fn(usize) -> f64,
    measured_in: impl Fn(usize) -> usize,
) -> Vec<(usize, f64)> {
    let bins: Vec<usize> = chosen.iter().map(|&a| coverage.bin_of(a)).collect();
    let held = |b: usize| measured_in(b) + bins.iter().filter(|&&x| x == b).count();
    let scale: Vec<f64> = bins.iter().map(|&b| weight(b) / (held(b) * held(b)) as f64).collect();
    let mut counts = vec![noise.min; chosen.len()];
    let mut budget = (noise.per_angle - noise.min) * chosen.len();
    while budget > 0 {
        let gain = |i: usize| {
            let j = counts[i];
            scale[i] * (noise.rho(chosen[i], j) - noise.rho(chosen[i], j + 1))
        };
        let best = (0..chosen.len())
            .filter(|&i| counts[i] < noise.max)
            .map(|i| (i, gain(i)))
            .max_by(|x, y| x.1.total_cmp(&y.1).then(y.0.cmp(&x.0)));
        match best {
            Some((i, g)) if g > 0.0 => {
                counts[i] += 1;
                budget -= 1;
            }
            _ => break,
        }
    }
    chosen.iter().zip(counts).map(|(&a, j)| (j, noise.rho(a, j))).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::steering::choose_angles::ChooseAnglesParams;

    /// Two slices measured with up to `max` pairs, each bringing ρ_j = rho(j), far apart so that
    /// each chosen angle takes its own neighbour's noise.
    fn noise(min: usize, max: usize, per_angle: usize, rho: impl Fn(usize) -> f64) -> PairNoise {
        let by_count = [10.0, 140.0].iter().map(|&a| (a, (min..=max).map(&rho).collect())).collect();
        PairNoise { min, max, per_angle, by_count }
    }

    fn coverage() -> Coverage {
        Coverage::uniform(&ChooseAnglesParams::default())
    }

    /// Σ over the angles of scale × ρ_j: the predicted squared error the allocation leaves.
    fn objective(counts: &[usize], scale: &[f64], rho: &impl Fn(usize) -> f64) -> f64 {
        counts.iter().zip(scale).map(|(&j, s)| s * rho(j)).sum()
    }

    #[test]
    fn pairs_go_where_the_bins_weigh_most_and_the_budget_is_kept() {
        // Angle 20° lands in a bin weighing 100 times the bin of 130°; ρ = 1/j.
        let rho = |j: usize| 1.0 / j as f64;
        let pairs = noise(2, 8, 5, rho);
        let coverage = coverage();
        let heavy = coverage.bin_of(20.0);
        let weight = |b: usize| if b == heavy { 100.0 } else { 1.0 };
        let spent = allocate(&[20.0, 130.0], &pairs, &coverage, weight, |_| 0);
        let counts: Vec<usize> = spent.iter().map(|s| s.0).collect();
        // The budget is 2 × 5 = 10: the heavy angle takes every pair it can use (8), the light
        // one the minimum (2). By hand: the light angle's first extra pair gains 1·(½ − ⅓) =
        // 0.17, the heavy one's last 100·(1/7 − 1/8) = 1.8.
        assert_eq!(counts, vec![8, 2]);
        assert_eq!(spent[0].1, 1.0 / 8.0);
        // The greedy allocation is the best of all that keep the budget (brute force).
        let scale = [100.0, 1.0];
        let best = (2..=8)
            .flat_map(|a| (2..=8).map(move |b| [a, b]))
            .filter(|c| c[0] + c[1] <= 10)
            .map(|c| objective(&c, &scale, &rho))
            .fold(f64::INFINITY, f64::min);
        assert_eq!(objective(&counts, &scale, &rho), best);
        // And better than 5 pairs everywhere, as the plan would measure without choosing.
        assert!(objective(&counts, &scale, &rho) < objective(&[5, 5], &scale, &rho));
    }

    #[test]
    fn a_bin_already_measured_gains_less_from_each_pair() {
        // Equal weights, but 20°'s bin holds two measured slices: a slice there is averaged with
        // them (Σρ/n², n = 3), so its pairs gain 9 times less than at 130°, whose bin is empty.
        let rho = |j: usize| 1.0 / j as f64;
        let pairs = noise(3, 6, 4, rho);
        let coverage = coverage();
        let held = coverage.bin_of(20.0);
        let spent = allocate(&[20.0, 130.0], &pairs, &coverage, |_| 1.0, |b| if b == held { 2 } else { 0 });
        assert_eq!(spent.iter().map(|s| s.0).collect::<Vec<_>>(), vec![3, 5]);
    }

    #[test]
    fn pairs_that_lower_no_noise_are_left_unspent() {
        // ρ stops falling after 3 pairs: the rest of the budget would buy nothing.
        let rho = |j: usize| if j <= 3 { 1.0 / j as f64 } else { 1.0 / 3.0 };
        let pairs = noise(2, 8, 6, rho);
        let spent = allocate(&[20.0, 130.0], &pairs, &coverage(), |_| 1.0, |_| 0);
        assert_eq!(spent.iter().map(|s| s.0).collect::<Vec<_>>(), vec![3, 3]);
    }

    #[test]
    fn a_new_slice_takes_the_nearest_slice_that_measured_as_many_pairs() {
        // 10° measured 2 pairs only (a sparse angle), 140° all 4 (a dense one): at 20°, ρ_2
        // comes from 10° and ρ_3 from 140°, the nearest slice that has it.
        let pairs =
            PairNoise { min: 2, max: 4, per_angle: 3, by_count: vec![(10.0, vec![0.5]), (140.0, vec![0.9, 0.3, 0.2])] };
        assert_eq!(pairs.rho(20.0, 2), 0.5);
        assert_eq!(pairs.rho(20.0, 3), 0.3);
    }
}
