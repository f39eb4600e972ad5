//! Summary statistics of error lists (numpy semantics: population std, even-count median = mean
//! of the two middle values).

use serde::Serialize;

use crate::error::{MetricsError, Result};

/// RMSE, mean, median, population std, min and max of a list of errors.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Summary {
    /// Number of values.
    pub count: usize,
    /// `sqrt(mean(x²))`.
    pub rmse: f64,
    /// Arithmetic mean.
    pub mean: f64,
    /// Median (mean of the two middle values for an even count).
    pub median: f64,
    /// Population standard deviation (divides by n).
    pub std: f64,
    /// Smallest value.
    pub min: f64,
    /// Largest value.
    pub max: f64,
}

/// Median of the values (mean of the two middle ones for an even count); NaN when empty.
pub fn median(values: &[f64]) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Mean and population standard deviation; NaN for both when empty.
pub fn mean_std(values: &[f64]) -> (f64, f64) {
    if values.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
    (mean, var.sqrt())
}

/// Summarises a non-empty list of values.
pub fn summarize(values: &[f64]) -> Result<Summary> {
    if values.is_empty() {
        return Err(MetricsError::input("no values to summarise"));
    }
    let n = values.len() as f64;
    let (mean, std) = mean_std(values);
    Ok(Summary {
        count: values.len(),
        rmse: (values.iter().map(|x| x * x).sum::<f64>() / n).sqrt(),
        mean,
        median: median(values),
        std,
        min: values.iter().copied().fold(f64::INFINITY, f64::min),
        max: values.iter().copied().fold(f64::NEG_INFINITY, f64::max),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_of_even_count_is_mean_of_middle_two() {
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), 2.5);
        assert_eq!(median(&[5.0, 1.0, 3.0]), 3.0);
        assert!(median(&[]).is_nan());
    }

    #[test]
    fn summary_by_hand() {
        let s = summarize(&[3.0, 4.0]).unwrap();
        assert_eq!(s.count, 2);
        assert!((s.rmse - 12.5f64.sqrt()).abs() < 1e-15);
        assert_eq!(
            (s.mean, s.median, s.std, s.min, s.max),
            (3.5, 3.5, 0.5, 3.0, 4.0)
        );
    }

    #[test]
    fn empty_summary_is_an_error() {
        let e = summarize(&[]).unwrap_err().to_string();
        assert!(e.contains("no values"), "{e}");
    }
}
