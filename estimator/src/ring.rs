//! A fixed-capacity ring buffer: allocated once in `new`, never again.
//!
//! Used as the sensor model's delay line (fixes in flight) and as the estimator's history
//! of filter states and IMU inputs (the delayed-fusion horizon). Index 0 is the oldest entry.

/// FIFO of at most `capacity` entries; pushing onto a full buffer drops the oldest.
#[derive(Clone, Debug)]
pub struct Ring<T: Copy> {
    data: Vec<T>,
    capacity: usize,
    head: usize,
    len: usize,
}

impl<T: Copy> Ring<T> {
    /// An empty buffer holding up to `capacity` (at least 1) entries.
    pub fn new(capacity: usize) -> Self {
        let capacity = capacity.max(1);
        Self {
            data: Vec::with_capacity(capacity),
            capacity,
            head: 0,
            len: 0,
        }
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn is_full(&self) -> bool {
        self.len == self.capacity
    }

    pub fn clear(&mut self) {
        self.head = 0;
        self.len = 0;
    }

    fn slot(&self, i: usize) -> usize {
        (self.head + i) % self.capacity
    }

    /// Appends `value`; returns the dropped oldest entry when the buffer was full.
    pub fn push(&mut self, value: T) -> Option<T> {
        if self.len == self.capacity {
            let k = self.head;
            let old = self.data[k];
            self.data[k] = value;
            self.head = (self.head + 1) % self.capacity;
            return Some(old);
        }
        let k = self.slot(self.len);
        if k < self.data.len() {
            self.data[k] = value;
        } else {
            // Only while filling the preallocated storage the first time: no reallocation.
            self.data.push(value);
        }
        self.len += 1;
        None
    }

    /// Removes and returns the oldest entry.
    pub fn pop_front(&mut self) -> Option<T> {
        if self.len == 0 {
            return None;
        }
        let old = self.data[self.head];
        self.head = (self.head + 1) % self.capacity;
        self.len -= 1;
        Some(old)
    }

    /// The `i`-th oldest entry.
    pub fn get(&self, i: usize) -> Option<&T> {
        if i < self.len {
            self.data.get(self.slot(i))
        } else {
            None
        }
    }

    /// The `i`-th oldest entry, mutable.
    pub fn get_mut(&mut self, i: usize) -> Option<&mut T> {
        if i < self.len {
            let k = self.slot(i);
            self.data.get_mut(k)
        } else {
            None
        }
    }

    pub fn front(&self) -> Option<&T> {
        self.get(0)
    }

    pub fn back(&self) -> Option<&T> {
        self.len.checked_sub(1).and_then(|i| self.get(i))
    }

    pub fn back_mut(&mut self) -> Option<&mut T> {
        match self.len.checked_sub(1) {
            Some(i) => self.get_mut(i),
            None => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_ring_drops_the_oldest_and_keeps_order() {
        let mut r = Ring::new(3);
        assert!(r.is_empty());
        for k in 0..3 {
            assert_eq!(r.push(k), None);
        }
        assert!(r.is_full());
        assert_eq!(r.push(3), Some(0));
        assert_eq!(r.push(4), Some(1));
        let items: Vec<i32> = (0..r.len()).filter_map(|i| r.get(i).copied()).collect();
        assert_eq!(items, vec![2, 3, 4]);
        assert_eq!(r.front(), Some(&2));
        assert_eq!(r.back(), Some(&4));
        assert_eq!(r.get(3), None);
    }

    #[test]
    fn popping_and_pushing_wraps_around_without_growing() {
        let mut r = Ring::new(4);
        let allocated = r.data.capacity();
        let mut next = 0;
        let mut expect = 0;
        for round in 0..50 {
            for _ in 0..(round % 4 + 1) {
                if r.is_full() {
                    break;
                }
                r.push(next);
                next += 1;
            }
            while r.len() > 1 {
                assert_eq!(r.pop_front(), Some(expect));
                expect += 1;
            }
        }
        assert_eq!(r.data.capacity(), allocated);
        if let Some(v) = r.back_mut() {
            *v = -1;
        }
        assert_eq!(r.back(), Some(&-1));
        r.clear();
        assert_eq!(r.pop_front(), None);
        assert_eq!(r.back(), None);
    }
}
