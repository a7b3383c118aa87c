//! Seeds derived from a run's `--seed`, one per purpose and position, so every epoch's shuffle
//! and every batch's augmentation depend on (seed, epoch, batch) alone and a resumed run draws
//! exactly what an uninterrupted one would.

/// Purposes of derived seeds.
pub const SPLIT: u64 = 1;
pub const SHUFFLE: u64 = 2;
pub const BATCH: u64 = 3;
pub const TORCH: u64 = 4;
pub const REBALANCE: u64 = 5;

/// A seed for one purpose and position (e.g. `[BATCH, epoch, batch]`) derived from the run's
/// seed by splitmix64 mixing.
pub fn derive_seed(seed: u64, path: &[u64]) -> u64 {
    fn mix(mut z: u64) -> u64 {
        z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    path.iter().fold(mix(seed), |z, &v| mix(z ^ mix(v)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn derived_seeds_differ_by_purpose_and_position() {
        let seeds = [
            derive_seed(0, &[SHUFFLE, 1000]),
            derive_seed(1, &[SHUFFLE, 0]),
            derive_seed(0, &[BATCH, 1000]),
            derive_seed(0, &[BATCH, 1, 0]),
            derive_seed(0, &[BATCH, 0, 1]),
        ];
        for i in 0..seeds.len() {
            for j in i + 1..seeds.len() {
                assert_ne!(seeds[i], seeds[j], "{i} {j}");
            }
        }
        assert_eq!(derive_seed(7, &[SPLIT]), derive_seed(7, &[SPLIT]));
    }
}
