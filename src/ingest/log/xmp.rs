//! The XMP packet of a drone photo, and the `drone-dji` properties DJI writes in it: the height
//! above take-off (`RelativeAltitude`; EXIF's `GPSAltitude` is above sea level), the camera's
//! heading and tilt (`GimbalYawDegree`, `GimbalPitchDegree`), the aircraft's heading, and a
//! decimal position (`GpsLatitude`, and DJI's spelling `GpsLongtitude`).
//!
//! In a JPEG the packet is an APP1 segment named `http://ns.adobe.com/xap/1.0/`; the segments
//! before the image data are walked. Other containers (TIFF, PNG) are scanned for the packet's
//! `<x:xmpmeta>` element, the way the XMP specification lets a reader that does not know a
//! format find it. Either way only the first [`READ_LIMIT`] bytes of a file are read. The packet
//! is RDF/XML, parsed with roxmltree (no DTD, a bounded node count); a property may be an
//! attribute of an `rdf:Description` or an element, and names are matched without regard to
//! case (DJI writes `GpsLatitude` and `GPSLatitude` in different firmwares).

use std::io::Read;
use std::path::Path;

/// The namespace of DJI's properties.
pub const DJI_NAMESPACE: &str = "http://www.dji.com/drone-dji/1.0/";

/// How much of a file is read to find its packet: DJI's follows the EXIF segment, itself at
/// most 64 KiB, near the start of the file.
pub const READ_LIMIT: u64 = 1 << 20;

/// Nodes a packet may have; DJI's have about a hundred.
const NODE_LIMIT: u32 = 100_000;

const JPEG_XMP_NAME: &[u8] = b"http://ns.adobe.com/xap/1.0/\0";

/// The `drone-dji` properties a flight needs, each when the packet has it and it is a number.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct DjiTags {
    /// Metres above the take-off point.
    pub relative_altitude_m: Option<f64>,
    /// Metres above sea level.
    pub absolute_altitude_m: Option<f64>,
    /// The camera's heading, degrees clockwise from north (-180..180).
    pub gimbal_yaw_deg: Option<f64>,
    /// The camera's tilt, degrees (-90: straight down).
    pub gimbal_pitch_deg: Option<f64>,
    /// The aircraft's heading, degrees clockwise from north.
    pub flight_yaw_deg: Option<f64>,
    pub lat_deg: Option<f64>,
    pub lon_deg: Option<f64>,
}

impl DjiTags {
    /// Whether the packet held any of them.
    pub fn is_empty(&self) -> bool {
        *self == DjiTags::default()
    }
}

/// The XMP packet among the first bytes of a file, if it has one.
pub fn packet(bytes: &[u8]) -> Option<&[u8]> {
    if bytes.starts_with(&[0xFF, 0xD8]) {
        return jpeg_packet(bytes);
    }
    let start = find(bytes, b"<x:xmpmeta")?;
    let end = find(&bytes[start..], b"</x:xmpmeta>")? + start + b"</x:xmpmeta>".len();
    Some(&bytes[start..end])
}

fn find(haystack: &[u8], needle: &[u8]) -> Option<usize> {
    haystack.windows(needle.len()).position(|w| w == needle)
}

/// The payload of a JPEG's XMP APP1 segment, walking the markers up to the image data.
fn jpeg_packet(bytes: &[u8]) -> Option<&[u8]> {
    let mut at = 2;
    while at + 4 <= bytes.len() {
        if bytes[at] != 0xFF {
            return None;
        }
        let marker = bytes[at + 1];
        match marker {
            // Fill bytes before a marker.
            0xFF => {
                at += 1;
                continue;
            }
            // Markers without a length.
            0x01 | 0xD0..=0xD7 => {
                at += 2;
                continue;
            }
            // Start of scan or end of image: no XMP before the image data.
            0xDA | 0xD9 => return None,
            _ => {}
        }
        let length = usize::from(u16::from_be_bytes([bytes[at + 2], bytes[at + 3]]));
        if length < 2 {
            return None;
        }
        let (start, end) = (at + 4, (at + 2 + length).min(bytes.len()));
        if marker == 0xE1 && bytes[start..end].starts_with(JPEG_XMP_NAME) {
            return Some(&bytes[start + JPEG_XMP_NAME.len()..end]);
        }
        at += 2 + length;
    }
    None
}

/// Reads the first [`READ_LIMIT`] bytes of a file and returns its packet's DJI properties;
/// `None` when it has no packet.
///
/// # Errors
/// The file cannot be read, or its packet is not well-formed XML.
pub fn read_file(path: &Path) -> Result<Option<DjiTags>, String> {
    let file = std::fs::File::open(path).map_err(|e| e.to_string())?;
    let mut head = Vec::new();
    file.take(READ_LIMIT).read_to_end(&mut head).map_err(|e| e.to_string())?;
    from_bytes(&head)
}

/// The DJI properties of the packet among `bytes` (a file's first bytes); `None` without one.
///
/// # Errors
/// The packet is not well-formed XML.
pub fn from_bytes(bytes: &[u8]) -> Result<Option<DjiTags>, String> {
    match packet(bytes) {
        Some(packet) => dji_tags(&String::from_utf8_lossy(packet)).map(Some),
        None => Ok(None),
    }
}

/// The DJI properties of an XMP packet.
///
/// # Errors
/// The packet is not well-formed XML (or has more than a hundred thousand nodes).
pub fn dji_tags(packet: &str) -> Result<DjiTags, String> {
    // The packet wrapper's processing instructions and padding are fine for the parser; a byte
    // order mark is not.
    let text = packet.trim_start_matches('\u{feff}');
    let options = roxmltree::ParsingOptions { allow_dtd: false, nodes_limit: NODE_LIMIT, ..Default::default() };
    let document = roxmltree::Document::parse_with_options(text, options).map_err(|e| format!("XMP: {e}"))?;
    let mut tags = DjiTags::default();
    for node in document.descendants().filter(|n| n.is_element()) {
        let properties =
            node.attributes().filter(|a| a.namespace() == Some(DJI_NAMESPACE)).map(|a| (a.name(), a.value())).chain(
                (node.tag_name().namespace() == Some(DJI_NAMESPACE))
                    .then(|| (node.tag_name().name(), node.text().unwrap_or(""))),
            );
        for (name, value) in properties {
            let Ok(number) = value.trim().parse::<f64>() else { continue };
            if !number.is_finite() {
                continue;
            }
            let slot = match name.to_ascii_lowercase().as_str() {
                "relativealtitude" => &mut tags.relative_altitude_m,
                "absolutealtitude" => &mut tags.absolute_altitude_m,
                "gimbalyawdegree" => &mut tags.gimbal_yaw_deg,
                "gimbalpitchdegree" => &mut tags.gimbal_pitch_deg,
                "flightyawdegree" => &mut tags.flight_yaw_deg,
                "gpslatitude" | "latitude" => &mut tags.lat_deg,
                "gpslongitude" | "gpslongtitude" | "longitude" => &mut tags.lon_deg,
                _ => continue,
            };
            slot.get_or_insert(number);
        }
    }
    Ok(tags)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A packet as a DJI Phantom 4 Pro writes it (the values are the test's own), properties as
    /// attributes, signed with `+`, the longitude misspelt.
    const PHANTOM_4_PRO: &str = r#"<?xpacket begin="" id="W5M0MpCehiHzreSzNTczkc9d"?>
<x:xmpmeta xmlns:x="adobe:ns:meta/">
 <rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">
  <rdf:Description rdf:about="DJI Meta Data"
    xmlns:tiff="http://ns.adobe.com/tiff/1.0/"
    xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/"
   tiff:Make="DJI"
   tiff:Model="FC6310"
   drone-dji:AbsoluteAltitude="+118.42"
   drone-dji:RelativeAltitude="+80.10"
   drone-dji:GpsLatitude="38.89771200"
   drone-dji:GpsLongtitude="-77.03653400"
   drone-dji:GimbalRollDegree="+0.00"
   drone-dji:GimbalYawDegree="-10.90"
   drone-dji:GimbalPitchDegree="-89.90"
   drone-dji:FlightRollDegree="+1.40"
   drone-dji:FlightYawDegree="-10.70"
   drone-dji:FlightPitchDegree="+4.20"
   drone-dji:RtkFlag="0">
  </rdf:Description>
 </rdf:RDF>
</x:xmpmeta>
<?xpacket end="w"?>"#;

    #[test]
    fn dji_attributes_are_read_with_their_signs_and_spellings() {
        let tags = dji_tags(PHANTOM_4_PRO).unwrap();
        assert_eq!(
            tags,
            DjiTags {
                relative_altitude_m: Some(80.1),
                absolute_altitude_m: Some(118.42),
                gimbal_yaw_deg: Some(-10.9),
                gimbal_pitch_deg: Some(-89.9),
                flight_yaw_deg: Some(-10.7),
                lat_deg: Some(38.897712),
                lon_deg: Some(-77.036534),
            }
        );
    }

    #[test]
    fn properties_written_as_elements_are_read_too() {
        let packet = r#"<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">
            <rdf:Description xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/">
            <drone-dji:RelativeAltitude>+36.9</drone-dji:RelativeAltitude><drone-dji:GPSLongitude>149.0251</drone-dji:GPSLongitude>
            </rdf:Description></rdf:RDF></x:xmpmeta>"#;
        let tags = dji_tags(packet).unwrap();
        assert_eq!((tags.relative_altitude_m, tags.lon_deg, tags.gimbal_yaw_deg), (Some(36.9), Some(149.0251), None));
        // Another namespace's property of the same name is not DJI's.
        let other = PHANTOM_4_PRO.replace("http://www.dji.com/drone-dji/1.0/", "http://example.com/other/");
        assert!(dji_tags(&other).unwrap().is_empty());
    }

    #[test]
    fn the_packet_is_found_in_a_jpeg_after_its_exif_segment_and_not_after_the_image_data() {
        let mut jpeg = vec![0xFF, 0xD8];
        let exif = b"Exif\0\0II*\0";
        jpeg.extend([0xFF, 0xE1]);
        jpeg.extend(((exif.len() + 2) as u16).to_be_bytes());
        jpeg.extend(exif);
        let mut xmp = JPEG_XMP_NAME.to_vec();
        xmp.extend(PHANTOM_4_PRO.as_bytes());
        let mut with_xmp = jpeg.clone();
        with_xmp.extend([0xFF, 0xE1]);
        with_xmp.extend(((xmp.len() + 2) as u16).to_be_bytes());
        with_xmp.extend(&xmp);
        with_xmp.extend([0xFF, 0xDA, 0, 2, 0xFF, 0xD9]);
        assert_eq!(from_bytes(&with_xmp).unwrap().and_then(|t| t.relative_altitude_m), Some(80.1));
        // The same text inside the image data is not a packet.
        let mut after_scan = jpeg;
        after_scan.extend([0xFF, 0xDA, 0, 2]);
        after_scan.extend(PHANTOM_4_PRO.as_bytes());
        assert_eq!(from_bytes(&after_scan).unwrap(), None);
        // Outside a JPEG, the packet is found by its element.
        let mut tiff = b"II*\0 some header bytes ".to_vec();
        tiff.extend(PHANTOM_4_PRO.as_bytes());
        assert_eq!(from_bytes(&tiff).unwrap().and_then(|t| t.gimbal_pitch_deg), Some(-89.9));
    }

    #[test]
    fn a_broken_packet_is_an_error_naming_xmp_and_a_truncated_jpeg_is_no_packet() {
        let broken = PHANTOM_4_PRO.replace("</rdf:Description>", "");
        assert!(dji_tags(&broken).unwrap_err().starts_with("XMP: "));
        let dtd = format!("<!DOCTYPE x [<!ENTITY a \"b\">]>{PHANTOM_4_PRO}");
        assert!(dji_tags(&dtd).is_err());
        for bytes in [&[0xFF, 0xD8][..], &[0xFF, 0xD8, 0xFF, 0xE1, 0xFF][..], &[0xFF, 0xD8, 0xFF, 0xE1, 0, 0][..]] {
            assert_eq!(from_bytes(bytes).unwrap(), None);
        }
    }
}
