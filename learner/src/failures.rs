//! A count of failures that are survived (a write to a full disk, a chore of the loop),
//! and when to say so: the 1st, 2nd, 4th, 8th… so that a lasting fault does not flood
//! the log.

/// Failures survived so far.
#[derive(Debug, Default, Clone, Copy)]
pub struct Failures(u64);

impl Failures {
    /// Counts one; returns the count when this one should be logged.
    pub fn count(&mut self) -> Option<u64> {
        self.0 += 1;
        self.0.is_power_of_two().then_some(self.0)
    }

    pub fn get(&self) -> u64 {
        self.0
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn logs_at_powers_of_two() {
        let mut f = super::Failures::default();
        let logged: Vec<u64> = (0..9).filter_map(|_| f.count()).collect();
        assert_eq!(logged, vec![1, 2, 4, 8]);
        assert_eq!(f.get(), 9);
    }
}
