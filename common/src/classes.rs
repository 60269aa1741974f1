//! The 13 semantic classes, with CARLA 0.8's ids (kept stable: they are written into data sets,
//! label images and model manifests).

/// A semantic class. The discriminant is the id stored in label images.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u8)]
pub enum Class {
    Unlabeled = 0,
    Building = 1,
    Fence = 2,
    Other = 3,
    Pedestrian = 4,
    Pole = 5,
    RoadLine = 6,
    Road = 7,
    Sidewalk = 8,
    Vegetation = 9,
    Vehicle = 10,
    Wall = 11,
    TrafficSign = 12,
}

/// Number of classes (the decoder's output channels).
pub const NUM_CLASSES: usize = 13;

impl Class {
    /// Every class, in id order.
    pub const ALL: [Class; NUM_CLASSES] = [
        Class::Unlabeled,
        Class::Building,
        Class::Fence,
        Class::Other,
        Class::Pedestrian,
        Class::Pole,
        Class::RoadLine,
        Class::Road,
        Class::Sidewalk,
        Class::Vegetation,
        Class::Vehicle,
        Class::Wall,
        Class::TrafficSign,
    ];

    /// The class with this id, if any.
    pub fn from_id(id: u8) -> Option<Class> {
        Class::ALL.get(id as usize).copied()
    }

    /// The id written into label images.
    pub fn id(self) -> u8 {
        self as u8
    }

    /// snake_case name, as used in JSON reports.
    pub fn name(self) -> &'static str {
        match self {
            Class::Unlabeled => "unlabeled",
            Class::Building => "building",
            Class::Fence => "fence",
            Class::Other => "other",
            Class::Pedestrian => "pedestrian",
            Class::Pole => "pole",
            Class::RoadLine => "road_line",
            Class::Road => "road",
            Class::Sidewalk => "sidewalk",
            Class::Vegetation => "vegetation",
            Class::Vehicle => "vehicle",
            Class::Wall => "wall",
            Class::TrafficSign => "traffic_sign",
        }
    }

    /// Display colour of the label palette (CARLA's semantic segmentation palette), RGB.
    pub fn color(self) -> [u8; 3] {
        match self {
            Class::Unlabeled => [0, 0, 0],
            Class::Building => [70, 70, 70],
            Class::Fence => [190, 153, 153],
            Class::Other => [250, 170, 160],
            Class::Pedestrian => [220, 20, 60],
            Class::Pole => [153, 153, 153],
            Class::RoadLine => [157, 234, 50],
            Class::Road => [128, 64, 128],
            Class::Sidewalk => [244, 35, 232],
            Class::Vegetation => [107, 142, 35],
            Class::Vehicle => [0, 0, 142],
            Class::Wall => [102, 102, 156],
            Class::TrafficSign => [220, 220, 0],
        }
    }
}

/// Colour-codes a label image (one class id per pixel) into RGB with [`Class::color`].
/// Ids outside the table are drawn white so that they stand out.
pub fn colorize(labels: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(labels.len() * 3);
    colorize_into(labels, &mut out);
    out
}

/// As [`colorize`], appended to `out` (no allocation once it has the capacity).
pub fn colorize_into(labels: &[u8], out: &mut Vec<u8>) {
    for &id in labels {
        out.extend_from_slice(&Class::from_id(id).map_or([255, 255, 255], Class::color));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_are_carla_08_ids() {
        for (i, c) in Class::ALL.iter().enumerate() {
            assert_eq!(c.id() as usize, i);
            assert_eq!(Class::from_id(i as u8), Some(*c));
        }
        assert_eq!(Class::Road.id(), 7);
        assert_eq!(Class::RoadLine.id(), 6);
        assert_eq!(Class::TrafficSign.id(), 12);
        assert_eq!(Class::from_id(13), None);
    }

    #[test]
    fn palette_colours_are_distinct() {
        let mut colours: Vec<_> = Class::ALL.iter().map(|c| c.color()).collect();
        colours.sort();
        colours.dedup();
        assert_eq!(colours.len(), NUM_CLASSES);
        assert_eq!(colorize(&[7, 200]), vec![128, 64, 128, 255, 255, 255]);
    }
}
