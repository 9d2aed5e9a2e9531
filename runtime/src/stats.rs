//! Order statistics of timing samples, the one helper every bench program and tool uses.

/// Percentiles of a sample, in the sample's unit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Summary {
    /// Number of values.
    pub n: usize,
    /// Smallest value.
    pub min: f64,
    /// 10th percentile.
    pub p10: f64,
    /// Median.
    pub median: f64,
    /// 90th percentile.
    pub p90: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Largest value.
    pub max: f64,
}

impl Summary {
    /// The percentiles of `values` (nearest rank on the sorted copy; NaN everywhere for an
    /// empty sample). NaNs sort last.
    pub fn of(values: &[f64]) -> Summary {
        let mut s = values.to_vec();
        s.sort_by(f64::total_cmp);
        let at = |q: f64| {
            if s.is_empty() {
                f64::NAN
            } else {
                s[((s.len() - 1) as f64 * q).round() as usize]
            }
        };
        Summary {
            n: s.len(),
            min: at(0.0),
            p10: at(0.1),
            median: at(0.5),
            p90: at(0.9),
            p99: at(0.99),
            max: at(1.0),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_percentiles() {
        let v: Vec<f64> = (0..=100).rev().map(f64::from).collect();
        let s = Summary::of(&v);
        assert_eq!(
            (s.n, s.min, s.median, s.p99, s.max),
            (101, 0.0, 50.0, 99.0, 100.0)
        );
        assert_eq!((s.p10, s.p90), (10.0, 90.0));
        let one = Summary::of(&[3.5]);
        assert_eq!((one.median, one.p99), (3.5, 3.5));
        assert!(Summary::of(&[]).median.is_nan());
    }
}
