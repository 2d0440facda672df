//! Order statistics: the one median that the solver's statistics, the
//! capture's exposure checks, the reports and the benchmarks share.

use std::cmp::Ordering;

/// Floats ordered totally (`total_cmp`: NaN after every number).
pub trait TotalOrder: Copy {
    fn total_order(&self, other: &Self) -> Ordering;
}

impl TotalOrder for f32 {
    fn total_order(&self, other: &Self) -> Ordering {
        self.total_cmp(other)
    }
}

impl TotalOrder for f64 {
    fn total_order(&self, other: &Self) -> Ordering {
        self.total_cmp(other)
    }
}

/// The median of `values`, reordering them, or `None` when there are none.
///
/// For an even count it is the upper of the two middle values: the value at
/// `len / 2` in ascending order, so it is always one that was measured.
/// Linear time (a selection, not a sort).
#[must_use]
pub fn median_in_place<T: TotalOrder>(values: &mut [T]) -> Option<T> {
    if values.is_empty() {
        return None;
    }
    let mid = values.len() / 2;
    Some(*values.select_nth_unstable_by(mid, T::total_order).1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_median_is_the_sorted_middle_and_the_upper_one_of_an_even_count() {
        assert_eq!(median_in_place::<f64>(&mut []), None);
        assert_eq!(median_in_place(&mut [3.0f64]), Some(3.0));
        assert_eq!(median_in_place(&mut [5.0f64, 1.0, 3.0]), Some(3.0));
        assert_eq!(median_in_place(&mut [4.0f32, 1.0, 3.0, 2.0]), Some(3.0));
        // NaN sorts last, as `total_cmp` orders it.
        assert_eq!(median_in_place(&mut [f64::NAN, 1.0, 2.0]), Some(2.0));
        // Against sorting, on a shuffled run.
        let mut v: Vec<f64> = (0..101).map(|i| f64::from((i * 37) % 101)).collect();
        let mut sorted = v.clone();
        sorted.sort_by(f64::total_cmp);
        assert_eq!(median_in_place(&mut v), Some(sorted[50]));
    }
}
