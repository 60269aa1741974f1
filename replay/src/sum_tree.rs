//! A sum tree: a fixed number of non-negative weights with O(log n) updates and O(log n)
//! prefix-sum search, which is what proportional (prioritized) sampling needs.

/// Non-negative weights (priorities) over the indices `0..capacity`.
///
/// Stored as a complete binary tree in one array: the root at 1, the children of node `i` at
/// `2i` and `2i + 1`, and the leaves, padded with zeros up to a power of two, at
/// `leaves..2 * leaves`. Every inner node holds the sum of its two children, recomputed from
/// them on each update, so the sums never drift however many updates are made.
#[derive(Clone, Debug, PartialEq)]
pub struct SumTree {
    capacity: usize,
    leaves: usize,
    nodes: Vec<f64>,
}

impl SumTree {
    /// A tree of `capacity` weights, all zero. `capacity` must be at least 1.
    pub fn new(capacity: usize) -> Self {
        assert!(capacity > 0, "a sum tree needs at least one index");
        let leaves = capacity.next_power_of_two();
        SumTree {
            capacity,
            leaves,
            nodes: vec![0.0; 2 * leaves],
        }
    }

    /// Sets the weight of `index` (which must be below the capacity) to `priority`, a finite,
    /// non-negative number.
    pub fn set(&mut self, index: usize, priority: f64) {
        assert!(
            index < self.capacity,
            "index {index} out of a sum tree of {}",
            self.capacity
        );
        debug_assert!(
            priority.is_finite() && priority >= 0.0,
            "bad priority {priority}"
        );
        let mut node = self.leaves + index;
        self.nodes[node] = priority;
        while node > 1 {
            node /= 2;
            self.nodes[node] = self.nodes[2 * node] + self.nodes[2 * node + 1];
        }
    }

    /// The weight of `index` (which must be below the capacity).
    pub fn get(&self, index: usize) -> f64 {
        assert!(
            index < self.capacity,
            "index {index} out of a sum tree of {}",
            self.capacity
        );
        self.nodes[self.leaves + index]
    }

    /// The sum of all weights.
    pub fn total(&self) -> f64 {
        self.nodes[1]
    }

    /// The index `i` whose weight covers `mass` on the line of prefix sums, that is
    /// `sum(w[..i]) <= mass < sum(w[..=i])`, for `mass` in `[0, total)`. Drawing `mass`
    /// uniformly in that range therefore picks `i` with probability `w[i] / total`.
    ///
    /// Always returns an index below the capacity, and one of non-zero weight when the total is
    /// positive: the search never descends into a subtree whose sum is zero unless everything
    /// to its right is zero too, so rounding at the upper end of the range lands on the last
    /// index of non-zero weight, and the zero padding beyond the capacity is never reached.
    pub fn find(&self, mass: f64) -> usize {
        let mut mass = mass;
        let mut node = 1;
        while node < self.leaves {
            let left = self.nodes[2 * node];
            let right = self.nodes[2 * node + 1];
            if mass >= left && right > 0.0 {
                mass -= left;
                node = 2 * node + 1;
            } else {
                node *= 2;
            }
        }
        node - self.leaves
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use latentdrive_common::Rng;

    #[test]
    fn totals_follow_updates() {
        let mut tree = SumTree::new(5);
        for i in 0..5 {
            tree.set(i, i as f64);
        }
        assert_eq!(tree.total(), 10.0);
        tree.set(2, 7.5);
        assert_eq!(tree.get(2), 7.5);
        assert_eq!(tree.total(), 15.5);
        tree.set(4, 0.0);
        assert_eq!(tree.total(), 11.5);
    }

    #[test]
    fn find_uses_half_open_prefix_intervals() {
        let mut tree = SumTree::new(3);
        tree.set(0, 1.0);
        tree.set(1, 0.0);
        tree.set(2, 2.0);
        assert_eq!(tree.find(0.0), 0);
        assert_eq!(tree.find(0.999), 0);
        // Exactly on the boundary belongs to the next index of non-zero weight.
        assert_eq!(tree.find(1.0), 2);
        assert_eq!(tree.find(2.999), 2);
        // At or past the total (rounding), the last index of non-zero weight; never padding.
        assert_eq!(tree.find(3.0), 2);
        assert_eq!(tree.find(1e9), 2);
    }

    #[test]
    fn find_never_returns_padding_or_zero_weights() {
        let mut tree = SumTree::new(5);
        tree.set(1, 1.0);
        for mass in [-1.0, 0.0, 0.5, 1.0, 2.0, f64::INFINITY] {
            let i = tree.find(mass);
            assert!(i < 5, "mass {mass} gave {i}");
        }
        assert_eq!(tree.find(0.5), 1);
        assert_eq!(tree.find(1.0), 1);
        assert_eq!(
            SumTree::new(5).find(0.0),
            0,
            "an all-zero tree still answers an index"
        );
    }

    #[test]
    fn sampling_frequencies_match_weights() {
        // A capacity that is not a power of two, with a zero weight among the others.
        let weights = [3.0, 0.0, 1.0, 6.0, 0.5, 2.5, 4.0];
        let mut tree = SumTree::new(weights.len());
        for (i, &w) in weights.iter().enumerate() {
            tree.set(i, w);
        }
        let total: f64 = weights.iter().sum();
        assert!((tree.total() - total).abs() < 1e-12);
        let draws = 200_000;
        let mut counts = [0u64; 7];
        let mut rng = Rng::new(11);
        for _ in 0..draws {
            counts[tree.find(rng.f64() * tree.total())] += 1;
        }
        for (i, &w) in weights.iter().enumerate() {
            let p = w / total;
            let expected = draws as f64 * p;
            let sigma = (draws as f64 * p * (1.0 - p)).sqrt();
            let got = counts[i] as f64;
            assert!(
                (got - expected).abs() <= 5.0 * sigma + 1.0,
                "index {i}: {got} draws, expected {expected:.0} ± {sigma:.0}"
            );
        }
        assert_eq!(counts[1], 0, "a zero weight is never drawn");
    }
}
