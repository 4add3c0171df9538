//! Colours: a fixed palette for series and two sequential colour maps for heatmaps.

/// An sRGB colour.
pub type Rgb = (u8, u8, u8);

/// Series colours, in order (the Tableau 10 palette, readable on white).
pub const PALETTE: [Rgb; 10] = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
];

/// A sequential colour map from the low end of a range to the high end.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Colormap {
    /// White to dark red-brown: "darker means more", as in the paper's figures.
    #[default]
    Oranges,
    /// White to dark blue.
    Blues,
    /// Perceptually uniform dark purple → green → yellow.
    Viridis,
}

impl Colormap {
    fn anchors(self) -> &'static [Rgb] {
        match self {
            Colormap::Oranges => &[
                (255, 245, 235),
                (253, 208, 162),
                (253, 141, 60),
                (217, 72, 1),
                (127, 39, 4),
            ],
            Colormap::Blues => &[
                (247, 251, 255),
                (198, 219, 239),
                (107, 174, 214),
                (33, 113, 181),
                (8, 48, 107),
            ],
            Colormap::Viridis => &[
                (68, 1, 84),
                (59, 82, 139),
                (33, 145, 140),
                (94, 201, 98),
                (253, 231, 37),
            ],
        }
    }

    /// The colour at `t` in [0, 1] (clamped; NaN gives the low end).
    pub fn at(self, t: f64) -> Rgb {
        let a = self.anchors();
        let t = if t.is_nan() { 0.0 } else { t.clamp(0.0, 1.0) };
        let x = t * (a.len() - 1) as f64;
        let i = (x.floor() as usize).min(a.len() - 2);
        let f = x - i as f64;
        let mix = |p: u8, q: u8| (p as f64 + (q as f64 - p as f64) * f).round() as u8;
        (
            mix(a[i].0, a[i + 1].0),
            mix(a[i].1, a[i + 1].1),
            mix(a[i].2, a[i + 1].2),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ends_and_clamping() {
        let m = Colormap::Oranges;
        assert_eq!(m.at(0.0), (255, 245, 235));
        assert_eq!(m.at(1.0), (127, 39, 4));
        assert_eq!(m.at(2.0), m.at(1.0));
        assert_eq!(m.at(f64::NAN), m.at(0.0));
        let mid = Colormap::Viridis.at(0.5);
        assert_eq!(mid, (33, 145, 140));
    }
}
