//! What other software records about a stack in its TIFF ImageDescription: ImageJ/Fiji's key=value
//! block (hyperstack dimensions, slice spacing, unit) and OME-XML's `Pixels` element (dimensions,
//! order, physical sizes with units). rims reads these so a stack saved from Fiji or a microscope's
//! OME exporter brings its voxel size, and so a multi-channel or multi-frame file is never read as
//! interleaved slices.
//!
//! Axes: a page's columns are x, its rows z, the page (slice) index y (see the conventions), so
//! ImageJ's pixel width → dx, pixel height → dz, slice spacing → dy; OME's PhysicalSizeX → dx,
//! PhysicalSizeY → dz, PhysicalSizeZ → dy.

use crate::geometry::VoxelSize;

/// Where a page index falls in a hyperstack, and the calibration it was saved with.
#[derive(Debug, Clone, PartialEq)]
pub struct Hyperstack {
    /// "ImageJ" or "OME".
    pub source: &'static str,
    pub channels: usize,
    pub slices: usize,
    pub frames: usize,
    /// Dimension order of the pages, fastest first, over the letters C, Z, T.
    pub order: [char; 3],
    /// Pixel width, slice spacing and pixel height in mm, where the file says (and in a unit rims
    /// knows).
    pub voxel_mm: Option<[f64; 3]>,
}

impl Hyperstack {
    /// The 0-based channel of page `page`.
    pub fn channel_of(&self, page: usize) -> usize {
        let mut rest = page;
        for letter in self.order {
            let n = match letter {
                'C' => self.channels,
                'Z' => self.slices,
                _ => self.frames,
            }
            .max(1);
            if letter == 'C' {
                return rest % n;
            }
            rest /= n;
        }
        0
    }

    pub fn voxel(&self) -> Option<VoxelSize> {
        let [dx, dy, dz] = self.voxel_mm?;
        VoxelSize::new(dx, dy, dz).ok()
    }
}

/// Millimetres per unit, for the unit names ImageJ and OME write.
fn mm_per(unit: &str) -> Option<f64> {
    let u = unit.trim().to_lowercase();
    Some(match u.as_str() {
        "mm" | "millimeter" | "millimetre" | "millimeters" | "millimetres" => 1.0,
        "micron" | "microns" | "um" | "µm" | "μm" | "\\u00b5m" | "micrometer" | "micrometre" => 1e-3,
        "nm" | "nanometer" | "nanometre" => 1e-6,
        "cm" | "centimeter" | "centimetre" => 10.0,
        "m" | "meter" | "metre" => 1000.0,
        "inch" | "in" | "inches" => 25.4,
        _ => return None,
    })
}

fn positive(x: f64) -> Option<f64> {
    (x.is_finite() && x > 0.0).then_some(x)
}

/// Parse ImageJ's description (`ImageJ=1.54f\nimages=20\nchannels=2\nslices=10\nunit=micron\n
/// spacing=0.5\n…`). `resolution` is XResolution and YResolution (pixels per unit) from the TIFF
/// tags, where present.
pub fn parse_imagej(text: &str, resolution: Option<(f64, f64)>) -> Option<Hyperstack> {
    if !text.starts_with("ImageJ=") {
        return None;
    }
    let get = |key: &str| {
        text.lines().find_map(|l| l.strip_prefix(key).and_then(|r| r.strip_prefix('=')).map(str::trim))
    };
    let count = |v: Option<&str>| v.and_then(|s| s.parse::<usize>().ok()).filter(|&n| n >= 1).unwrap_or(1);
    let channels = count(get("channels"));
    let slices = count(get("slices"));
    let frames = count(get("frames"));
    let unit = get("unit").map(str::to_string);
    // ImageJ writes `spacing` for stacks only (and then only when it is not 1 unit): a single
    // page without it says nothing about the slice spacing.
    let images = count(get("images"));
    let spacing = match get("spacing") {
        Some(s) => s.parse::<f64>().ok(),
        None if images > 1 || slices > 1 => Some(1.0),
        None => None,
    };
    let voxel_mm = (|| {
        let per = mm_per(unit.as_deref()?)?;
        let (xres, yres) = resolution?;
        let dx = positive(1.0 / xres)? * per;
        let dz = positive(1.0 / yres)? * per;
        let dy = positive(spacing?)? * per;
        Some([dx, dy, dz])
    })();
    Some(Hyperstack { source: "ImageJ", channels, slices, frames, order: ['C', 'Z', 'T'], voxel_mm })
}

/// The attributes of the first element named `name` (with or without a namespace prefix).
fn element_attributes<'a>(xml: &'a str, name: &str) -> Option<Vec<(&'a str, &'a str)>> {
    let mut from = 0;
    let start = loop {
        let at = from + xml[from..].find('<')?;
        let tag = &xml[at + 1..];
        let local = tag.split([' ', '\t', '\r', '\n', '>', '/']).next().unwrap_or("");
        let local = local.rsplit(':').next().unwrap_or(local);
        if local == name {
            break at + 1;
        }
        from = at + 1;
    };
    let body = &xml[start..];
    let end = body.find('>')?;
    let mut body = &body[..end];
    body = body.split_once(char::is_whitespace).map_or("", |(_, rest)| rest);
    let mut attrs = Vec::new();
    while let Some(eq) = body.find('=') {
        let key = body[..eq].trim();
        let rest = body[eq + 1..].trim_start();
        let quote = rest.chars().next()?;
        if quote != '"' && quote != '\'' {
            return None;
        }
        let close = rest[1..].find(quote)?;
        attrs.push((key, &rest[1..1 + close]));
        body = &rest[close + 2..];
    }
    Some(attrs)
}

/// Parse an OME-XML description's `Pixels` element.
pub fn parse_ome(text: &str) -> Option<Hyperstack> {
    if !text.contains("<OME") && !text.contains(":OME") {
        return None;
    }
    let attrs = element_attributes(text, "Pixels")?;
    let get = |key: &str| attrs.iter().find(|(k, _)| *k == key).map(|(_, v)| *v);
    let count = |key: &str| get(key).and_then(|s| s.parse::<usize>().ok()).filter(|&n| n >= 1).unwrap_or(1);
    let order = get("DimensionOrder").unwrap_or("XYCZT");
    let letters: Vec<char> = order.chars().skip(2).collect();
    let order = match letters.as_slice() {
        [a, b, c] if [*a, *b, *c].iter().all(|l| "CZT".contains(*l)) && a != b && b != c && a != c => {
            [*a, *b, *c]
        }
        _ => return None,
    };
    // OME's default unit is the micrometre.
    let size = |axis: &str| -> Option<f64> {
        let v = positive(get(&format!("PhysicalSize{axis}"))?.parse().ok()?)?;
        let unit = get(&format!("PhysicalSize{axis}Unit")).unwrap_or("µm");
        Some(v * mm_per(unit)?)
    };
    let voxel_mm = (|| Some([size("X")?, size("Z")?, size("Y")?]))();
    Some(Hyperstack {
        source: "OME",
        channels: count("SizeC"),
        slices: count("SizeZ"),
        frames: count("SizeT"),
        order,
        voxel_mm,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn imagej_hyperstack_and_calibration() {
        let text = "ImageJ=1.54f\nimages=20\nchannels=2\nslices=10\nhyperstack=true\nmode=composite\nunit=micron\nspacing=250.0\nloop=false\n";
        let h = parse_imagej(text, Some((5.0, 4.0))).unwrap();
        assert_eq!((h.channels, h.slices, h.frames), (2, 10, 1));
        let v = h.voxel_mm.unwrap();
        assert!((v[0] - 2e-4).abs() < 1e-12 && (v[1] - 0.25).abs() < 1e-12 && (v[2] - 2.5e-4).abs() < 1e-12);
        assert_eq!((h.channel_of(0), h.channel_of(1), h.channel_of(2)), (0, 1, 0));
        // No unit: no calibration.
        assert_eq!(parse_imagej("ImageJ=1.5\nimages=3\n", Some((1.0, 1.0))).unwrap().voxel_mm, None);
        // Spacing omitted in a stack means 1 unit.
        let h = parse_imagej("ImageJ=1.5\nimages=4\nslices=4\nunit=mm\n", Some((5.0, 5.0))).unwrap();
        assert_eq!(h.voxel_mm, Some([0.2, 1.0, 0.2]));
        assert_eq!(parse_imagej("rims voxel_mm=1,1,1", None), None);
        // A single page (a slice saved on its own) has no slice spacing.
        assert_eq!(parse_imagej("ImageJ=1.5\nunit=mm\n", Some((5.0, 5.0))).unwrap().voxel_mm, None);
    }

    #[test]
    fn ome_pixels_element() {
        let text = r#"<?xml version="1.0"?><OME xmlns="http://www.openmicroscopy.org/Schemas/OME/2016-06"><Image ID="Image:0"><Pixels ID="Pixels:0" DimensionOrder="XYZCT" Type="uint8" SizeX="4" SizeY="3" SizeZ="5" SizeC="2" SizeT="1" PhysicalSizeX="200" PhysicalSizeY="250" PhysicalSizeZ="0.3" PhysicalSizeZUnit="mm"><Channel ID="Channel:0:0"/></Pixels></Image></OME>"#;
        let h = parse_ome(text).unwrap();
        assert_eq!((h.channels, h.slices, h.frames, h.order), (2, 5, 1, ['Z', 'C', 'T']));
        let v = h.voxel_mm.unwrap();
        assert!((v[0] - 0.2).abs() < 1e-12 && (v[1] - 0.3).abs() < 1e-12 && (v[2] - 0.25).abs() < 1e-12);
        // Pages 0–4 are channel 0, 5–9 channel 1.
        assert_eq!((h.channel_of(4), h.channel_of(5)), (0, 1));
        assert_eq!(parse_ome("<OME><Pixels DimensionOrder=\"XYQQT\"/></OME>"), None);
        assert_eq!(parse_ome("<OME><Pixels SizeX=\"4></OME>"), None);
        assert_eq!(parse_ome("no xml"), None);
    }
}
