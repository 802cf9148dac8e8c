//! Pictures of maps and paths (PNG), like the paper's Fig. 1: rooms in
//! colour with a legend, walls dark, the start marked, and a path drawn
//! through cell centres.

use std::path::Path;
use std::sync::Once;

use anyhow::{Context, Result, anyhow};
use plotters::prelude::*;
use plotters::style::FontStyle;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use world::{Cell, GridMap};

/// A path to draw over the map.
#[derive(Clone, Debug, PartialEq)]
pub struct Overlay {
    /// What the path is, for the legend (say, `water: 31 steps (optimal)`).
    pub caption: String,
    /// The cells visited, as (row, column), from the start.
    pub cells: Vec<(usize, usize)>,
}

/// Pixels per grid cell.
pub const CELL_PX: u32 = 28;
const LEGEND_PX: u32 = 250;
const TITLE_PX: u32 = 34;

/// Wall colour.
pub const WALL: RGBColor = RGBColor(58, 58, 64);
/// Free, unlabelled cell colour.
pub const FLOOR: RGBColor = RGBColor(250, 250, 247);
/// The path's colour.
pub const PATH: RGBColor = RGBColor(220, 40, 40);

/// Room colours, one per proposition in the map's (sorted) order.
pub const PALETTE: [RGBColor; 12] = [
    RGBColor(141, 211, 199),
    RGBColor(255, 237, 111),
    RGBColor(190, 186, 218),
    RGBColor(251, 128, 114),
    RGBColor(128, 177, 211),
    RGBColor(253, 180, 98),
    RGBColor(179, 222, 105),
    RGBColor(252, 205, 229),
    RGBColor(204, 235, 197),
    RGBColor(188, 128, 189),
    RGBColor(217, 217, 217),
    RGBColor(255, 255, 179),
];

/// Registers the embedded fonts with plotters (once).
pub fn fonts() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The embedded DejaVu Sans is a valid font; failing here is a bug.
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            dejavu::sans::regular(),
        );
        let _ = plotters::style::register_font("sans-serif", FontStyle::Bold, dejavu::sans::bold());
    });
}

/// The colour of a proposition's cells.
pub fn prop_color(index: usize) -> RGBColor {
    PALETTE[index % PALETTE.len()]
}

/// The image size for a map: (width, height) in pixels.
pub fn image_size(map: &GridMap) -> (u32, u32) {
    let w = map.width() as u32 * CELL_PX + LEGEND_PX;
    let h = (map.height() as u32 * CELL_PX + TITLE_PX)
        .max(TITLE_PX + 40 + 24 * (map.props().len() as u32 + 3));
    (w, h)
}

/// The pixel at the centre of a cell.
pub fn cell_center(row: usize, col: usize) -> (i32, i32) {
    (
        (col as u32 * CELL_PX + CELL_PX / 2) as i32,
        (TITLE_PX + row as u32 * CELL_PX + CELL_PX / 2) as i32,
    )
}

/// Draws `map` (and `overlay`) into a PNG at `out`.
pub fn render(map: &GridMap, title: &str, overlay: Option<&Overlay>, out: &Path) -> Result<()> {
    fonts();
    let (w, h) = image_size(map);
    let root = BitMapBackend::new(out, (w, h)).into_drawing_area();
    let err = |e: &dyn std::fmt::Display| anyhow!("drawing {}: {e}", out.display());
    root.fill(&WHITE).map_err(|e| err(&e))?;
    root.draw(&Text::new(
        title.to_string(),
        (10, 8),
        font(18.0).style(FontStyle::Bold),
    ))
    .map_err(|e| err(&e))?;
    draw_cells(&root, map, &err)?;
    draw_names(&root, map, &err)?;
    draw_start(&root, map, &err)?;
    if let Some(o) = overlay {
        draw_path(&root, o, &err)?;
    }
    draw_legend(&root, map, overlay, &err)?;
    root.present()
        .with_context(|| format!("writing {}", out.display()))?;
    Ok(())
}

/// The picture being drawn.
type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// A drawing error, naming the file.
type DrawErr<'a> = &'a dyn Fn(&dyn std::fmt::Display) -> anyhow::Error;

/// The sans-serif font at `size`.
fn font(size: f64) -> FontDesc<'static> {
    ("sans-serif", size).into_font()
}

/// Every cell: walls, floor, and each proposition's colour, with a faint
/// grid over the free cells.
fn draw_cells(root: &Area<'_>, map: &GridMap, err: DrawErr<'_>) -> Result<()> {
    for r in 0..map.height() {
        for c in 0..map.width() {
            let color = match map.cell(r as isize, c as isize) {
                Cell::Wall => WALL,
                Cell::Free(None) => FLOOR,
                Cell::Free(Some(k)) => prop_color(k as usize),
            };
            let x0 = (c as u32 * CELL_PX) as i32;
            let y0 = (TITLE_PX + r as u32 * CELL_PX) as i32;
            let rect = [(x0, y0), (x0 + CELL_PX as i32, y0 + CELL_PX as i32)];
            root.draw(&Rectangle::new(rect, color.filled()))
                .map_err(|e| err(&e))?;
            if color != WALL {
                root.draw(&Rectangle::new(
                    rect,
                    RGBColor(225, 225, 222).stroke_width(1),
                ))
                .map_err(|e| err(&e))?;
            }
        }
    }
    Ok(())
}

/// Names on the rooms: a single-letter proposition in each of its cells
/// (LPOPL's objects), a longer name once at the centre of its cells.
fn draw_names(root: &Area<'_>, map: &GridMap, err: DrawErr<'_>) -> Result<()> {
    for (k, name) in map.props().iter().enumerate() {
        let cells: Vec<(usize, usize)> = (0..map.height())
            .flat_map(|r| (0..map.width()).map(move |c| (r, c)))
            .filter(|&(r, c)| map.cell(r as isize, c as isize) == Cell::Free(Some(k as u8)))
            .collect();
        let spots: Vec<(i32, i32)> = if name.chars().count() == 1 {
            cells.iter().map(|&(r, c)| cell_center(r, c)).collect()
        } else if cells.len() >= 6 {
            let n = cells.len() as f64;
            let (mr, mc) = cells
                .iter()
                .fold((0.0, 0.0), |(a, b), &(r, c)| (a + r as f64, b + c as f64));
            let (x, y) = cell_center((mr / n).round() as usize, (mc / n).round() as usize);
            vec![(x, y)]
        } else {
            Vec::new()
        };
        let size = if name.chars().count() == 1 {
            15.0
        } else {
            13.0
        };
        let style = font(size)
            .color(&RGBColor(40, 40, 40))
            .pos(Pos::new(HPos::Center, VPos::Center));
        for (x, y) in spots {
            root.draw(&Text::new(name.replace('_', " "), (x, y), style.clone()))
                .map_err(|e| err(&e))?;
        }
    }
    Ok(())
}

/// The start cell `A`.
fn draw_start(root: &Area<'_>, map: &GridMap, err: DrawErr<'_>) -> Result<()> {
    let (sr, sc) = map.start();
    let (sx, sy) = cell_center(sr, sc);
    root.draw(&Circle::new(
        (sx, sy),
        (CELL_PX / 3) as i32,
        RGBColor(30, 140, 60).filled(),
    ))
    .map_err(|e| err(&e))?;
    let centered = Pos::new(HPos::Center, VPos::Center);
    root.draw(&Text::new(
        "A",
        (sx, sy),
        font(14.0)
            .style(FontStyle::Bold)
            .color(&WHITE)
            .pos(centered),
    ))
    .map_err(|e| err(&e))?;
    Ok(())
}

/// The overlay's path, cell to cell, and a dot where it ends.
fn draw_path(root: &Area<'_>, o: &Overlay, err: DrawErr<'_>) -> Result<()> {
    let points: Vec<(i32, i32)> = o.cells.iter().map(|&(r, c)| cell_center(r, c)).collect();
    // Segment by segment: a thick polyline that turns back on itself
    // (into a doorway and out again) leaves gaps at the turn.
    for pair in points.windows(2) {
        root.draw(&PathElement::new(pair.to_vec(), PATH.stroke_width(4)))
            .map_err(|e| err(&e))?;
    }
    for &p in &points {
        root.draw(&Circle::new(p, 3, PATH.filled()))
            .map_err(|e| err(&e))?;
    }
    if let Some(&end) = points.last() {
        root.draw(&Circle::new(end, (CELL_PX / 3) as i32, PATH.filled()))
            .map_err(|e| err(&e))?;
    }
    Ok(())
}

/// The legend: each proposition's colour, the wall, the start and the
/// overlay's caption.
fn draw_legend(
    root: &Area<'_>,
    map: &GridMap,
    overlay: Option<&Overlay>,
    err: DrawErr<'_>,
) -> Result<()> {
    let lx = (map.width() as u32 * CELL_PX + 16) as i32;
    let mut ly = (TITLE_PX + 8) as i32;
    let entry = |color: RGBColor, text: &str, ly: &mut i32| -> Result<()> {
        root.draw(&Rectangle::new(
            [(lx, *ly), (lx + 18, *ly + 18)],
            color.filled(),
        ))
        .map_err(|e| err(&e))?;
        root.draw(&Rectangle::new(
            [(lx, *ly), (lx + 18, *ly + 18)],
            BLACK.stroke_width(1),
        ))
        .map_err(|e| err(&e))?;
        root.draw(&Text::new(text.to_string(), (lx + 26, *ly + 1), font(15.0)))
            .map_err(|e| err(&e))?;
        *ly += 24;
        Ok(())
    };
    for (k, p) in map.props().iter().enumerate() {
        entry(prop_color(k), p, &mut ly)?;
    }
    entry(WALL, "wall", &mut ly)?;
    entry(RGBColor(30, 140, 60), "start (A)", &mut ly)?;
    if let Some(o) = overlay {
        entry(PATH, &o.caption, &mut ly)?;
    }
    Ok(())
}
