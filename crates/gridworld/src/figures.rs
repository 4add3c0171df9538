//! Drawing the grid world with `anneal-plot`: the board with its terminals, policies as arrows,
//! per-state and per-state-action heatmaps.

use crate::model::{GridWorld, Policy, A};
use anneal_plot::{Arrow, CellLabel, Colormap, Fill, GridPlot};

/// Terminal cells: yellow, as in the paper's figures.
pub const TERMINAL: (u8, u8, u8) = (250, 214, 72);

/// An empty board: terminals in yellow with their reward, the start marked `S`.
pub fn board(world: &GridWorld, title: &str) -> GridPlot {
    let n = world.size();
    let mut g = GridPlot::new(title, n, n);
    for s in 0..world.n_states() {
        let (r, c) = world.coords(s);
        if world.is_terminal(s) {
            g = g.highlight(r, c, TERMINAL).label(CellLabel::new(
                r,
                c,
                reward_text(world.terminal_reward(s)),
            ));
        }
    }
    let (r, c) = world.coords(world.start());
    g.label(CellLabel::new(r, c, "S").colour((200, 0, 0)).corner())
}

fn reward_text(r: f64) -> String {
    if r == r.round() {
        format!("{r:.0}")
    } else {
        format!("{r}")
    }
}

/// One arrow per action and non-terminal state, of length proportional to π(a|s).
pub fn arrows(world: &GridWorld, pi: &Policy) -> Vec<Arrow> {
    let mut out = Vec::new();
    for s in (0..world.n_states()).filter(|&s| !world.is_terminal(s)) {
        let (r, c) = world.coords(s);
        for a in 0..A {
            let len = 0.46 * pi[s][a];
            if len < 0.02 {
                continue;
            }
            let (dx, dy) = match a {
                0 => (0.0, len),
                1 => (0.0, -len),
                2 => (-len, 0.0),
                _ => (len, 0.0),
            };
            out.push(Arrow::new(r, c, dx, dy));
        }
    }
    out
}

/// A board with a policy drawn as arrows.
pub fn policy_plot(world: &GridWorld, pi: &Policy, title: &str) -> GridPlot {
    board(world, title).arrows(arrows(world, pi))
}

/// A per-state heatmap (NaN at terminals), log colour over `range`.
pub fn state_heatmap(
    world: &GridWorld,
    values: &[f64],
    title: &str,
    bar: &str,
    range: (f64, f64),
) -> GridPlot {
    let v: Vec<f64> = (0..world.n_states())
        .map(|s| {
            if world.is_terminal(s) {
                f64::NAN
            } else {
                values[s]
            }
        })
        .collect();
    let mut g = board(world, title)
        .fill(Fill::Cells(v))
        .colormap(Colormap::Oranges)
        .log_colour(true)
        .colour_bar(bar);
    if range.0 > 0.0 && range.1 > range.0 {
        g = g.range(range.0, range.1);
    }
    g
}

/// A per-state-action heatmap: four triangles per cell (up, down, left, right).
pub fn action_heatmap(
    world: &GridWorld,
    values: &[[f64; A]],
    title: &str,
    bar: &str,
    range: (f64, f64),
) -> GridPlot {
    let v: Vec<[f64; A]> = (0..world.n_states())
        .map(|s| {
            if world.is_terminal(s) {
                [f64::NAN; A]
            } else {
                values[s]
            }
        })
        .collect();
    let mut g = board(world, title)
        .fill(Fill::Quarters(v))
        .colormap(Colormap::Oranges)
        .log_colour(true)
        .colour_bar(bar);
    if range.0 > 0.0 && range.1 > range.0 {
        g = g.range(range.0, range.1);
    }
    g
}

/// (lo, hi) for a log colour scale over finite positive values: hi is the maximum, lo is
/// `floor` or hi / 10⁴, whichever is larger.
pub fn log_range<'a>(values: impl IntoIterator<Item = &'a f64>, floor: f64) -> (f64, f64) {
    let hi = values
        .into_iter()
        .filter(|v| v.is_finite())
        .fold(0.0f64, |m, &v| m.max(v));
    if hi <= 0.0 {
        return (floor, floor * 10.0);
    }
    let lo = floor.max(hi * 1e-4).min(hi * 0.1);
    (lo, hi)
}
