//! The ROS map_server format: a PGM image (P5, 8 bit; occupied 0, free 254, unknown 205; the
//! first row is the top of the map) and a YAML file with `image`, `resolution`, `origin`,
//! `negate`, `occupied_thresh` and `free_thresh`; and a PNG preview of the same image.

use std::path::{Path, PathBuf};

use thiserror::Error;

use super::grid::{Cell, GridGeometry, OccupancyMap};

/// A map that could not be written or read.
#[derive(Debug, Error)]
pub enum MapError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// A file is empty.
    #[error("{path}: empty file")]
    Empty {
        /// The file.
        path: String,
    },
    /// A file is not a valid map file.
    #[error("{path}: {reason}")]
    Malformed {
        /// The file.
        path: String,
        /// What is wrong.
        reason: String,
    },
}

/// The thresholds written to and read from the YAML.
pub const OCCUPIED_THRESH: f64 = 0.65;
/// Free below this occupancy.
pub const FREE_THRESH: f64 = 0.196;

fn pixel(c: Cell) -> u8 {
    match c {
        Cell::Occupied => 0,
        Cell::Free => 254,
        Cell::Unknown => 205,
    }
}

/// The image rows (top row first).
fn image(map: &OccupancyMap) -> Vec<u8> {
    let g = map.geometry;
    let mut out = Vec::with_capacity(g.len());
    for j in (0..g.height).rev() {
        for i in 0..g.width {
            out.push(pixel(map.cells[g.index(i, j)]));
        }
    }
    out
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> MapError + '_ {
    move |source| MapError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// Writes `dir/NAME.pgm`, `dir/NAME.yaml` and `dir/NAME.png`; returns the YAML's path.
///
/// # Errors
/// [`MapError::Io`] if a file cannot be written.
pub fn save(map: &OccupancyMap, dir: &Path, name: &str) -> Result<PathBuf, MapError> {
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    let g = map.geometry;
    let pixels = image(map);
    let pgm_path = dir.join(format!("{name}.pgm"));
    let mut pgm = format!("P5\n# trolley map\n{} {}\n255\n", g.width, g.height).into_bytes();
    pgm.extend_from_slice(&pixels);
    std::fs::write(&pgm_path, pgm).map_err(io_err(&pgm_path))?;
    let yaml_path = dir.join(format!("{name}.yaml"));
    let yaml = format!(
        "image: {name}.pgm\nresolution: {}\norigin: [{}, {}, 0.0]\nnegate: 0\noccupied_thresh: {OCCUPIED_THRESH}\nfree_thresh: {FREE_THRESH}\n",
        g.resolution, g.origin[0], g.origin[1]
    );
    std::fs::write(&yaml_path, yaml).map_err(io_err(&yaml_path))?;
    let png_path = dir.join(format!("{name}.png"));
    let file = std::fs::File::create(&png_path).map_err(io_err(&png_path))?;
    let mut enc = png::Encoder::new(
        std::io::BufWriter::new(file),
        g.width as u32,
        g.height as u32,
    );
    enc.set_color(png::ColorType::Grayscale);
    enc.set_depth(png::BitDepth::Eight);
    let png_err = |e: png::EncodingError| MapError::Io {
        path: png_path.display().to_string(),
        source: std::io::Error::other(e.to_string()),
    };
    let mut w = enc.write_header().map_err(png_err)?;
    w.write_image_data(&pixels).map_err(png_err)?;
    w.finish().map_err(png_err)?;
    Ok(yaml_path)
}

fn malformed(path: &Path, reason: impl Into<String>) -> MapError {
    MapError::Malformed {
        path: path.display().to_string(),
        reason: reason.into(),
    }
}

fn read(path: &Path) -> Result<Vec<u8>, MapError> {
    let bytes = std::fs::read(path).map_err(io_err(path))?;
    if bytes.is_empty() {
        return Err(MapError::Empty {
            path: path.display().to_string(),
        });
    }
    Ok(bytes)
}

/// The fields of a map YAML.
#[derive(Clone, Debug, PartialEq)]
struct MapYaml {
    image: String,
    resolution: f64,
    origin: [f64; 2],
    negate: bool,
    occupied_thresh: f64,
    free_thresh: f64,
}

fn parse_yaml(path: &Path, text: &str) -> Result<MapYaml, MapError> {
    let mut image = None;
    let mut resolution = None;
    let mut origin = None;
    let mut negate = Some(false);
    let mut occupied = None;
    let mut free = None;
    let num = |key: &str, v: &str| -> Result<f64, MapError> {
        v.trim()
            .parse::<f64>()
            .ok()
            .filter(|x| x.is_finite())
            .ok_or_else(|| malformed(path, format!("`{key}`: not a number: `{}`", v.trim())))
    };
    for (n, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let (key, value) = line
            .split_once(':')
            .ok_or_else(|| malformed(path, format!("line {}: expected `key: value`", n + 1)))?;
        let value = value.trim();
        match key.trim() {
            "image" => image = Some(value.trim_matches(['"', '\'']).to_owned()),
            "resolution" => resolution = Some(num("resolution", value)?),
            "origin" => {
                let inner = value
                    .strip_prefix('[')
                    .and_then(|v| v.strip_suffix(']'))
                    .ok_or_else(|| malformed(path, "`origin`: expected [x, y, yaw]"))?;
                let parts: Vec<&str> = inner.split(',').collect();
                if parts.len() != 3 {
                    return Err(malformed(path, "`origin`: expected [x, y, yaw]"));
                }
                let yaw = num("origin", parts[2])?;
                if yaw != 0.0 {
                    return Err(malformed(path, "`origin`: a rotated map is not supported"));
                }
                origin = Some([num("origin", parts[0])?, num("origin", parts[1])?]);
            }
            "negate" => {
                negate = Some(match value {
                    "0" | "false" => false,
                    "1" | "true" => true,
                    _ => {
                        return Err(malformed(
                            path,
                            format!("`negate`: expected 0 or 1, got `{value}`"),
                        ));
                    }
                });
            }
            "occupied_thresh" => occupied = Some(num("occupied_thresh", value)?),
            "free_thresh" => free = Some(num("free_thresh", value)?),
            // other map_server keys (mode) are accepted and ignored
            _ => {}
        }
    }
    let need = |name: &str| malformed(path, format!("missing `{name}`"));
    let y = MapYaml {
        image: image.ok_or_else(|| need("image"))?,
        resolution: resolution.ok_or_else(|| need("resolution"))?,
        origin: origin.ok_or_else(|| need("origin"))?,
        negate: negate.unwrap_or(false),
        occupied_thresh: occupied.ok_or_else(|| need("occupied_thresh"))?,
        free_thresh: free.ok_or_else(|| need("free_thresh"))?,
    };
    if y.resolution <= 0.0 {
        return Err(malformed(path, "`resolution` must be positive"));
    }
    if !(0.0..=1.0).contains(&y.free_thresh)
        || !(0.0..=1.0).contains(&y.occupied_thresh)
        || y.free_thresh >= y.occupied_thresh
    {
        return Err(malformed(
            path,
            "thresholds must satisfy 0 <= free_thresh < occupied_thresh <= 1",
        ));
    }
    Ok(y)
}

/// Parses a binary (P5) or ASCII (P2) PGM: `(width, height, maxval, pixels)`.
fn parse_pgm(path: &Path, bytes: &[u8]) -> Result<(usize, usize, u32, Vec<u32>), MapError> {
    let mut pos = 0;
    let mut token = |bytes: &[u8]| -> Option<String> {
        loop {
            while pos < bytes.len() && bytes[pos].is_ascii_whitespace() {
                pos += 1;
            }
            if pos < bytes.len() && bytes[pos] == b'#' {
                while pos < bytes.len() && bytes[pos] != b'\n' {
                    pos += 1;
                }
            } else {
                break;
            }
        }
        let start = pos;
        while pos < bytes.len() && !bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        (pos > start).then(|| String::from_utf8_lossy(&bytes[start..pos]).into_owned())
    };
    let magic = token(bytes).ok_or_else(|| malformed(path, "no PGM header"))?;
    if magic != "P5" && magic != "P2" {
        return Err(malformed(
            path,
            format!("not a PGM image (magic `{magic}`)"),
        ));
    }
    let mut field = |name: &str| -> Result<usize, MapError> {
        token(bytes)
            .and_then(|t| t.parse::<usize>().ok())
            .filter(|v| *v > 0)
            .ok_or_else(|| malformed(path, format!("bad PGM {name}")))
    };
    let width = field("width")?;
    let height = field("height")?;
    let maxval = field("maxval")?;
    if maxval > 65535 {
        return Err(malformed(path, "bad PGM maxval"));
    }
    let n = width
        .checked_mul(height)
        .ok_or_else(|| malformed(path, "PGM too large"))?;
    let pixels: Vec<u32> = if magic == "P5" {
        // one whitespace byte after maxval
        let data = bytes.get(pos + 1..).unwrap_or(&[]);
        let bpp = if maxval > 255 { 2 } else { 1 };
        if data.len() < n * bpp {
            return Err(malformed(
                path,
                format!("truncated PGM: {} of {} bytes", data.len(), n * bpp),
            ));
        }
        if bpp == 1 {
            data[..n].iter().map(|b| u32::from(*b)).collect()
        } else {
            data[..2 * n]
                .chunks(2)
                .map(|c| (u32::from(c[0]) << 8) | u32::from(c[1]))
                .collect()
        }
    } else {
        let mut px = Vec::with_capacity(n);
        for _ in 0..n {
            let t = token(bytes).ok_or_else(|| malformed(path, "truncated PGM"))?;
            px.push(
                t.parse::<u32>()
                    .map_err(|_| malformed(path, "bad PGM pixel"))?,
            );
        }
        px
    };
    Ok((width, height, maxval as u32, pixels))
}

/// Loads a map from its YAML file (the image path is relative to the YAML's directory).
///
/// # Errors
/// [`MapError::Io`] (unreadable), [`MapError::Empty`] or [`MapError::Malformed`] (naming the
/// field or the problem), for the YAML or the image.
pub fn load(yaml_path: &Path) -> Result<OccupancyMap, MapError> {
    let text = read(yaml_path)?;
    let text = String::from_utf8(text).map_err(|_| malformed(yaml_path, "not UTF-8 text"))?;
    let y = parse_yaml(yaml_path, &text)?;
    let image_path = yaml_path
        .parent()
        .map_or_else(|| PathBuf::from(&y.image), |d| d.join(&y.image));
    let bytes = read(&image_path)?;
    let (width, height, maxval, pixels) = parse_pgm(&image_path, &bytes)?;
    let geometry = GridGeometry {
        resolution: y.resolution,
        origin: y.origin,
        width,
        height,
    };
    let mut cells = vec![Cell::Unknown; width * height];
    for (k, p) in pixels.iter().enumerate() {
        let (row, i) = (k / width, k % width);
        let j = height - 1 - row;
        let v = f64::from(*p) / f64::from(maxval);
        let occ = if y.negate { v } else { 1.0 - v };
        cells[geometry.index(i, j)] = if occ > y.occupied_thresh {
            Cell::Occupied
        } else if occ < y.free_thresh {
            Cell::Free
        } else {
            Cell::Unknown
        };
    }
    Ok(OccupancyMap { geometry, cells })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        let d =
            std::env::temp_dir().join(format!("trolley-map-test-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn sample() -> OccupancyMap {
        let geometry = GridGeometry {
            resolution: 0.05,
            origin: [-1.5, 2.25],
            width: 7,
            height: 4,
        };
        let cells = (0..28)
            .map(|k| match k % 3 {
                0 => Cell::Occupied,
                1 => Cell::Free,
                _ => Cell::Unknown,
            })
            .collect();
        OccupancyMap { geometry, cells }
    }

    #[test]
    fn save_and_load_round_trip() {
        let dir = tmp("round");
        let m = sample();
        let yaml = save(&m, &dir, "map").unwrap();
        assert!(dir.join("map.png").is_file() && dir.join("map.pgm").is_file());
        let text = std::fs::read_to_string(&yaml).unwrap();
        for key in [
            "image:",
            "resolution:",
            "origin:",
            "occupied_thresh:",
            "free_thresh:",
            "negate:",
        ] {
            assert!(text.contains(key), "{key} in {text}");
        }
        let back = load(&yaml).unwrap();
        assert_eq!(back, m);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn bad_map_files_give_clear_errors() {
        let dir = tmp("bad");
        let yaml = save(&sample(), &dir, "map").unwrap();
        // missing
        let e = load(&dir.join("nope.yaml")).unwrap_err();
        assert!(matches!(e, MapError::Io { .. }), "{e}");
        // empty YAML
        let empty = dir.join("empty.yaml");
        std::fs::write(&empty, "").unwrap();
        assert!(matches!(load(&empty).unwrap_err(), MapError::Empty { .. }));
        // a field missing or malformed
        let text = std::fs::read_to_string(&yaml).unwrap();
        let bad = dir.join("bad.yaml");
        std::fs::write(&bad, text.replace("resolution: 0.05\n", "")).unwrap();
        let e = load(&bad).unwrap_err().to_string();
        assert!(e.contains("missing `resolution`"), "{e}");
        std::fs::write(&bad, text.replace("resolution: 0.05", "resolution: fine")).unwrap();
        let e = load(&bad).unwrap_err().to_string();
        assert!(
            e.contains("resolution") && e.contains("not a number"),
            "{e}"
        );
        std::fs::write(&bad, "just text\n").unwrap();
        assert!(matches!(
            load(&bad).unwrap_err(),
            MapError::Malformed { .. }
        ));
        // empty, truncated and wrong image
        let pgm = dir.join("map.pgm");
        let bytes = std::fs::read(&pgm).unwrap();
        std::fs::write(&pgm, b"").unwrap();
        assert!(matches!(load(&yaml).unwrap_err(), MapError::Empty { .. }));
        std::fs::write(&pgm, &bytes[..bytes.len() - 5]).unwrap();
        let e = load(&yaml).unwrap_err().to_string();
        assert!(e.contains("truncated"), "{e}");
        std::fs::write(&pgm, b"\x89PNG garbage").unwrap();
        let e = load(&yaml).unwrap_err().to_string();
        assert!(e.contains("not a PGM"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
