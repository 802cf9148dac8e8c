//! Text grid maps.
//!
//! A map file holds optional legend lines `K = Kitchen` (one letter, `=`,
//! a proposition name), blank lines and `#` comment lines, then the grid:
//! `X` is a wall, a space or `.` a free cell, `A` the start cell, and any
//! other letter a cell labelled with its legend's proposition; a lowercase
//! letter without a legend entry is the proposition named by the letter
//! (so the LPOPL craft maps load as they are). Outside the grid is wall.

use std::collections::BTreeMap;

use ltl::Pos;

/// The largest map side.
pub const MAX_SIDE: usize = 256;
/// The most distinct propositions one map may carry.
pub const MAX_MAP_PROPS: usize = ltl::formula::MAX_PROPOSITIONS;

/// A map that failed to load: file, position and reason.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{file}:{pos}: {msg}")]
pub struct MapError {
    /// The file the map came from.
    pub file: String,
    /// Where the problem is.
    pub pos: Pos,
    /// What is wrong, for a person.
    pub msg: String,
}

/// One grid cell.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Cell {
    /// Blocks movement.
    Wall,
    /// Free; `Some(i)` carries the map's proposition `i`.
    Free(Option<u8>),
}

/// A loaded grid map.
#[derive(Clone, Debug, PartialEq)]
pub struct GridMap {
    width: usize,
    height: usize,
    cells: Vec<Cell>,
    start: (usize, usize),
    props: Vec<String>,
}

impl GridMap {
    /// Loads a map from its bytes; `file` names it in errors.
    pub fn parse_bytes(file: &str, bytes: &[u8]) -> Result<GridMap, MapError> {
        let bytes = bytes.strip_prefix("\u{feff}".as_bytes()).unwrap_or(bytes);
        let text = std::str::from_utf8(bytes).map_err(|e| {
            let good = &bytes[..e.valid_up_to()];
            let line = 1 + good.iter().filter(|&&b| b == b'\n').count();
            let start = good.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
            let col = 1 + String::from_utf8_lossy(&good[start..]).chars().count();
            MapError {
                file: file.to_string(),
                pos: Pos { line, col },
                msg: "not UTF-8 text".into(),
            }
        })?;
        Self::parse(file, text)
    }

    /// Loads a map from its text; `file` names it in errors.
    pub fn parse(file: &str, text: &str) -> Result<GridMap, MapError> {
        let err = |line: usize, col: usize, msg: String| MapError {
            file: file.to_string(),
            pos: Pos { line, col },
            msg,
        };
        let lines: Vec<&str> = text.lines().collect();
        let (legend, first) = parse_legend(&lines, &err)?;
        let last = match (first..lines.len()).rev().find(|&j| !skippable(lines[j])) {
            Some(j) => j,
            None => {
                return Err(err(
                    lines.len().max(1),
                    1,
                    "no grid: the map has no rows".into(),
                ));
            }
        };
        let rows: Vec<(usize, Vec<char>)> = (first..=last)
            .filter(|&j| !lines[j].trim_start().starts_with('#'))
            .map(|j| (j + 1, lines[j].chars().collect()))
            .collect();
        let (first_line, width) = (rows[0].0, rows[0].1.len());
        if rows.len() > MAX_SIDE || width > MAX_SIDE {
            return Err(err(
                first_line,
                1,
                format!(
                    "the map is {}×{}; at most {MAX_SIDE}×{MAX_SIDE} is allowed",
                    width,
                    rows.len()
                ),
            ));
        }
        let (raw, mut names, start) = parse_grid(&rows, &legend, &err)?;
        if names.len() > MAX_MAP_PROPS {
            return Err(err(
                first_line,
                1,
                format!(
                    "the map carries {} propositions; at most {MAX_MAP_PROPS}",
                    names.len()
                ),
            ));
        }
        names.sort();
        let cells: Vec<Cell> = raw
            .into_iter()
            .map(|c| match c {
                Err(()) => Cell::Wall,
                Ok(None) => Cell::Free(None),
                Ok(Some(n)) => Cell::Free(Some(
                    names.iter().position(|m| *m == n).expect("collected") as u8,
                )),
            })
            .collect();
        if !cells.iter().any(|c| matches!(c, Cell::Free(_))) {
            return Err(err(first_line, 1, "the map has no free cell".into()));
        }
        let Some((sr, sc, _, _)) = start else {
            return Err(err(
                first_line,
                1,
                "no start cell: put one 'A' in the grid".into(),
            ));
        };
        Ok(GridMap {
            width,
            height: rows.len(),
            cells,
            start: (sr, sc),
            props: names,
        })
    }

    /// Columns.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Rows.
    pub fn height(&self) -> usize {
        self.height
    }

    /// The cell at (row, column); outside the grid is wall.
    pub fn cell(&self, row: isize, col: isize) -> Cell {
        if row < 0 || col < 0 || row as usize >= self.height || col as usize >= self.width {
            Cell::Wall
        } else {
            self.cells[row as usize * self.width + col as usize]
        }
    }

    /// The start cell (row, column).
    pub fn start(&self) -> (usize, usize) {
        self.start
    }

    /// The map's proposition names, sorted; a cell's `Some(i)` is `props()[i]`.
    pub fn props(&self) -> &[String] {
        &self.props
    }

    /// The distinct labels a free cell can carry: `None` for an unlabelled
    /// cell, then each proposition present.
    pub fn labels(&self) -> Vec<Option<&str>> {
        let mut out: Vec<Option<&str>> = Vec::new();
        if self.cells.contains(&Cell::Free(None)) {
            out.push(None);
        }
        out.extend(self.props.iter().map(|p| Some(p.as_str())));
        out
    }
}

/// A map line that holds nothing: blank, or a `#` comment.
fn skippable(l: &str) -> bool {
    l.trim().is_empty() || l.trim_start().starts_with('#')
}

/// A map's legend: each letter's proposition, and the line it was given
/// on.
type Legend = BTreeMap<char, (String, usize)>;

/// A map error at a line and column (1-based).
type ErrAt<'a> = &'a dyn Fn(usize, usize, String) -> MapError;

/// The legend (`K = Name` lines) at the top of a map: each letter's
/// proposition and the line it was given on, and the index of the line
/// the grid starts at.
fn parse_legend(lines: &[&str], err: ErrAt<'_>) -> Result<(Legend, usize), MapError> {
    let mut legend: BTreeMap<char, (String, usize)> = BTreeMap::new();
    let mut i = 0;
    while i < lines.len() {
        let line = lines[i];
        if skippable(line) {
            i += 1;
            continue;
        }
        let Some(eq) = line.find('=') else { break };
        let key = line[..eq].trim();
        let key_col = 1 + line[..eq].chars().take_while(|c| c.is_whitespace()).count();
        let mut key_chars = key.chars();
        let letter = match (key_chars.next(), key_chars.next()) {
            (Some(c), None) if c.is_ascii_alphabetic() => c,
            _ => {
                return Err(err(
                    i + 1,
                    key_col,
                    format!("a legend key is one letter, not '{key}'"),
                ));
            }
        };
        if letter == 'X' || letter == 'A' {
            return Err(err(
                i + 1,
                key_col,
                format!(
                    "'{letter}' is reserved ('X' is a wall, 'A' the start) and cannot be in the legend"
                ),
            ));
        }
        let name = line[eq + 1..].trim();
        let name_col = 1
            + line[..eq + 1].chars().count()
            + line[eq + 1..]
                .chars()
                .take_while(|c| c.is_whitespace())
                .count();
        if !ltl::is_prop_name(name) {
            return Err(err(
                i + 1,
                name_col,
                format!(
                    "'{name}' is not a valid proposition name (letters, digits and '_', starting with a letter or '_')"
                ),
            ));
        }
        if let Some((_, first)) = legend.get(&letter) {
            return Err(err(
                i + 1,
                key_col,
                format!("'{letter}' is already in the legend on line {first}"),
            ));
        }
        legend.insert(letter, (name.to_string(), i + 1));
        i += 1;
    }
    Ok((legend, i))
}

/// What the grid's cells read: `Err(())` a wall, `Ok(None)` free, `Ok(Some)`
/// a proposition's cell; the propositions in order of appearance; and the
/// start (row, column, line, column in the file).
type Grid = (
    Vec<Result<Option<String>, ()>>,
    Vec<String>,
    Option<(usize, usize, usize, usize)>,
);

/// Reads the grid's rows (each with its line number).
fn parse_grid(
    rows: &[(usize, Vec<char>)],
    legend: &Legend,
    err: ErrAt<'_>,
) -> Result<Grid, MapError> {
    let (first_line, width) = (rows[0].0, rows[0].1.len());
    let mut names: Vec<String> = Vec::new();
    let mut raw: Vec<Result<Option<String>, ()>> = Vec::with_capacity(rows.len() * width);
    let mut start: Option<(usize, usize, usize, usize)> = None;
    for (r, (line, row)) in rows.iter().enumerate() {
        if row.len() != width {
            return Err(err(
                *line,
                row.len().min(width) + 1,
                format!(
                    "this row has {} cells but the first row (line {first_line}) has {width}: every row must be as wide",
                    row.len()
                ),
            ));
        }
        for (c, &ch) in row.iter().enumerate() {
            if ch == 'A' {
                if let Some((_, _, l0, c0)) = start {
                    return Err(err(
                        *line,
                        c + 1,
                        format!("a second start cell 'A' (the first is at {l0}:{c0})"),
                    ));
                }
                start = Some((r, c, *line, c + 1));
            }
            let cell = parse_cell(ch, legend).map_err(|msg| err(*line, c + 1, msg))?;
            if let Ok(Some(name)) = &cell
                && !names.contains(name)
            {
                names.push(name.clone());
            }
            raw.push(cell);
        }
    }
    Ok((raw, names, start))
}

/// What one grid character is: `Err(())` a wall, `Ok(None)` a free cell
/// (the start's too), `Ok(Some(name))` a proposition's cell; the outer
/// `Err` says why it is none of these.
fn parse_cell(ch: char, legend: &Legend) -> Result<Result<Option<String>, ()>, String> {
    match ch {
        'X' => Ok(Err(())),
        ' ' | '.' | 'A' => Ok(Ok(None)),
        ch if ch.is_ascii_alphabetic() => match legend.get(&ch) {
            Some((name, _)) => Ok(Ok(Some(name.clone()))),
            None if ch.is_ascii_lowercase() => Ok(Ok(Some(ch.to_string()))),
            None => Err(format!(
                "'{ch}' has no legend entry: add a line '{ch} = Name' above the grid"
            )),
        },
        '\t' => Err("a tab in the grid: use spaces or '.' for free cells".into()),
        ch => Err(format!(
            "unexpected character '{}' in the grid (walls are 'X', free cells ' ' or '.')",
            ch.escape_debug()
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err(text: &str) -> String {
        GridMap::parse("m.map", text).unwrap_err().to_string()
    }

    #[test]
    fn legend_letters_and_bare_lowercase_letters_are_propositions() {
        let m = GridMap::parse(
            "m.map",
            "# home\nK = Kitchen\n\nXXXXX\nXAK.X\nXb  X\nXXXXX\n",
        )
        .unwrap();
        assert_eq!((m.width(), m.height()), (5, 4));
        assert_eq!(m.start(), (1, 1));
        assert_eq!(m.props(), ["Kitchen", "b"]);
        assert_eq!(m.cell(1, 2), Cell::Free(Some(0)));
        assert_eq!(m.cell(2, 1), Cell::Free(Some(1)));
        assert_eq!(m.cell(-1, 0), Cell::Wall);
        assert_eq!(m.cell(0, 7), Cell::Wall);
        assert_eq!(m.labels(), [None, Some("Kitchen"), Some("b")]);
    }

    #[test]
    fn errors_name_the_line_and_column() {
        assert_eq!(
            err("XXX\nXA\nXXX\n"),
            "m.map:2:3: this row has 2 cells but the first row (line 1) has 3: every row must be as wide"
        );
        assert_eq!(
            err("XXXX\nXAKX\n"),
            "m.map:2:3: 'K' has no legend entry: add a line 'K = Name' above the grid"
        );
        assert_eq!(
            err("AA\n"),
            "m.map:1:2: a second start cell 'A' (the first is at 1:1)"
        );
        assert_eq!(err("XXX\n"), "m.map:1:1: the map has no free cell");
        assert_eq!(
            err(" . \n"),
            "m.map:1:1: no start cell: put one 'A' in the grid"
        );
        assert_eq!(
            err("K = 9lives\nAK\n"),
            "m.map:1:5: '9lives' is not a valid proposition name (letters, digits and '_', starting with a letter or '_')"
        );
        assert_eq!(
            err("# nothing\n"),
            "m.map:1:1: no grid: the map has no rows"
        );
        assert!(err("A%\n").starts_with("m.map:1:2: unexpected character '%'"));
        assert!(err("KK = a\nA\n").starts_with("m.map:1:1: a legend key is one letter"));
    }

    #[test]
    fn maps_over_256_a_side_are_refused() {
        let row = format!("A{}\n", " ".repeat(256));
        assert!(err(&row).contains("at most 256×256"));
    }

    #[test]
    fn the_lpopl_craft_maps_load_as_they_are() {
        let m = GridMap::parse(
            "map_0.txt",
            include_str!("../../data/lpopl-craft/maps/map_0.txt"),
        )
        .unwrap();
        assert_eq!((m.width(), m.height()), (21, 21));
        assert_eq!(m.props(), ["a", "b", "c", "d", "e", "f", "g", "h", "s"]);
        assert_eq!(m.start(), (10, 10));
    }
}
