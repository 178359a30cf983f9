//! What the store tells the adaptive scheduler about each pixel's error — plain data, below the
//! decisions and the files ([`Estimates`]), and the luminance its second moment is taken of.

/// Luminance of a linear RGB value (Rec. 709), as the store's second moment uses.
pub fn luminance(c: [f32; 3]) -> f32 {
    0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2]
}

/// Per pixel in volume index order ((frame·H + y)·W + x): samples accepted and the variance estimate
/// ([`Record::variance`]; NaN with fewer than two results).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Estimates {
    pub count: Vec<u32>,
    pub variance: Vec<f32>,
}

impl Estimates {
    pub fn len(&self) -> usize {
        self.count.len()
    }

    pub fn is_empty(&self) -> bool {
        self.count.is_empty()
    }
}
