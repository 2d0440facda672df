//! PTM 1.2 files (`ptm_file`): the header parser, every layout's decoder
//! (raw RGB, LRGB, LUM; JPEG RGB and LRGB with reference planes, transforms
//! and side information), and what was read written back.

use std::path::Path;

use wedgelight_processing::ptm::PtmFormat;
use wedgelight_formats::ptm_file::{decode, encode, parse_header, PtmHeader};

pub fn target(data: &[u8]) {
    let path = Path::new("fuzz.ptm");
    let header = parse_header(data, path);
    let decoded = decode(data, path);
    let (header, fit) = match (header, decoded) {
        (Ok((h, start)), Ok((h2, fit))) => {
            assert_eq!(h, h2, "decode read another header than parse_header");
            assert_eq!(h.payload_bytes, data.len() - start);
            (h, fit)
        }
        (Err(e), Ok(_)) => panic!("decode accepted what parse_header refused: {e}"),
        (_, Err(e)) => {
            // One sentence that names the file.
            let message = e.to_string();
            assert!(message.contains("fuzz.ptm"), "{message}");
            assert!(!message.contains('\n'), "{message}");
            return;
        }
    };
    check_fit(&header, &fit);
    // Writing what was read gives a file that reads back the same size.
    if header.width * header.height <= 1 << 16 {
        let bytes = encode(&fit, None).expect("a fit that was read can be written");
        let (again, back) = decode(&bytes, path).expect("our own file reads back");
        assert_eq!((again.width, again.height), (header.width, header.height));
        assert_eq!(back.format, fit.format);
    }
}

fn check_fit(header: &PtmHeader, fit: &wedgelight_processing::ptm::PtmFit) {
    let pixels = header.width * header.height;
    assert_eq!((fit.width, fit.height), (header.width, header.height));
    let per_pixel = match fit.format {
        PtmFormat::Lrgb => 6,
        PtmFormat::Rgb => 18,
    };
    assert_eq!(fit.coefficients.len(), per_pixel * pixels);
    assert!(
        fit.coefficients.iter().all(|c| c.is_finite()),
        "a coefficient is not finite"
    );
    match fit.format {
        PtmFormat::Lrgb => {
            assert_eq!(fit.rgb.len(), pixels);
            assert!(fit.rgb.iter().flatten().all(|c| (0.0..=255.0).contains(c)));
        }
        PtmFormat::Rgb => assert!(fit.rgb.is_empty()),
    }
}
