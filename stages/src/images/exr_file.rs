//! Flat OpenEXR images in memory: one scanline part of f32 channels with text attributes, the
//! form every EXR this project reads or writes takes (raw frames, environment maps, renders).

use std::collections::BTreeMap;

#[derive(Debug, Clone, Default, PartialEq)]
pub struct FlatExr {
    pub width: usize,
    pub height: usize,
    /// Channel name and its values, row-major.
    pub channels: Vec<(String, Vec<f32>)>,
    /// Text attributes of the part (others are not read).
    pub attributes: BTreeMap<String, String>,
}

impl FlatExr {
    pub fn channel(&self, name: &str) -> Option<&[f32]> {
        self.channels.iter().find(|(n, _)| n == name).map(|(_, v)| v.as_slice())
    }
}

/// Reads the first valid layer, every channel as f32.
pub fn decode(bytes: &[u8]) -> Result<FlatExr, String> {
    use exr::prelude::*;
    let image = read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .first_valid_layer()
        .all_attributes()
        .from_buffered(std::io::Cursor::new(bytes))
        .map_err(|e| format!("not a readable EXR ({e})"))?;
    let layer = image.layer_data;
    let channels =
        layer.channel_data.list.iter().map(|c| (c.name.to_string(), c.sample_data.values_as_f32().collect())).collect();
    let attributes = layer
        .attributes
        .other
        .iter()
        .filter_map(|(k, v)| match v {
            AttributeValue::Text(t) => Some((k.to_string(), t.to_string())),
            _ => None,
        })
        .collect();
    Ok(FlatExr { width: layer.size.0, height: layer.size.1, channels, attributes })
}

/// Which lossless compression `encode_with` writes; every OpenEXR reader reads both.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lossless {
    /// zlib over 16 scanlines: the smallest files.
    Zip,
    /// Run lengths: a sixth of ZIP's time on renders, whose background and unexcited channels
    /// are runs of zeros (the main job's UV render: 0.42 → 0.07 s for `reradiation.exr`'s 153
    /// channels, 7.1 → 8.2 MB), for a render's three EXRs 17–22 % larger in all (a noisy
    /// picture's channels barely shrink under it: `spectral.exr` under daylight 1.8 → 2.6 MB).
    Rle,
}

/// `encode_with` ZIP.
pub fn encode(image: &FlatExr) -> Vec<u8> {
    encode_with(image, Lossless::Zip)
}

/// Writes losslessly compressed f32 channels (sorted by name, as EXR requires), byte-identical
/// for identical input. At most two text attributes: the `exr` crate keeps attributes in hash
/// maps, whose order changes from process to process, so one goes to the part's map and one to
/// the image's (each written alone, in a fixed order).
pub fn encode_with(image: &FlatExr, lossless: Lossless) -> Vec<u8> {
    use exr::prelude::*;
    assert!(image.attributes.len() <= 2, "exr_file::encode writes at most two text attributes");
    let list: Vec<AnyChannel<FlatSamples>> = image
        .channels
        .iter()
        .map(|(name, data)| AnyChannel::new(name.as_str(), FlatSamples::F32(data.clone())))
        .collect();
    let text = |(name, value): (&String, &String)| {
        (Text::from(name.as_str()), AttributeValue::Text(Text::from(value.as_str())))
    };
    let mut attributes = image.attributes.iter().map(text);
    let mut layer_attributes = LayerAttributes::default();
    layer_attributes.other.extend(attributes.next());
    let layer = Layer::new(
        (image.width, image.height),
        layer_attributes,
        match lossless {
            Lossless::Zip => Encoding::SMALL_LOSSLESS,
            Lossless::Rle => Encoding { compression: Compression::RLE, ..Encoding::SMALL_LOSSLESS },
        },
        AnyChannels::sort(SmallVec::from_vec(list)),
    );
    let mut exr_image = Image::from_layer(layer);
    exr_image.attributes.other.extend(attributes.next());
    let mut out = std::io::Cursor::new(Vec::new());
    // Sequential: the parallel writer's chunk order follows the thread pool.
    exr_image.write().non_parallel().to_buffered(&mut out).expect("EXR into memory");
    out.into_inner()
}

/// A flat image from named channels and text attributes.
pub fn image(width: usize, height: usize, channels: Vec<(String, Vec<f32>)>, attributes: &[(&str, &str)]) -> FlatExr {
    let attributes = attributes.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
    FlatExr { width, height, channels, attributes }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn channels_and_text_attributes_round_trip() {
        let original = image(
            3,
            2,
            vec![("S0.500,000000nm".into(), vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.5]), ("B".into(), vec![0.0; 6])],
            &[("spectralLayoutVersion", "1.0")],
        );
        let back = decode(&encode(&original)).unwrap();
        assert_eq!((back.width, back.height), (3, 2));
        assert_eq!(back.channel("S0.500,000000nm").unwrap(), &[1.0, 2.0, 3.0, 4.0, 5.0, 6.5]);
        assert_eq!(back.attributes["spectralLayoutVersion"], "1.0");
        // Two attributes, one per map: both read back (tests/stability.rs checks that the bytes
        // agree across processes).
        let two = image(1, 1, vec![("Y".into(), vec![1.0])], &[("a", "1"), ("b", "2")]);
        let bytes = encode(&two);
        assert_eq!(decode(&bytes).unwrap().attributes.len(), 2);
        assert_eq!(bytes, encode(&two));
        assert!(decode(b"junk").unwrap_err().contains("not a readable EXR"));
    }
}
