//! Weather presets: the lighting, colour and fog parameters of the RGB shading. The label
//! output of the shader never reads them, so weather cannot change a label pixel.

use latentdrive_common::config::Weather;

/// Shading parameters of one weather preset (linear RGB in [0, 1]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WeatherParams {
    /// Direction towards the sun (x, y ground, z up); normalized by the shader.
    pub sun_dir: [f32; 3],
    pub sun_color: [f32; 3],
    pub ambient: [f32; 3],
    /// Sky colour at the horizon (the clear colour) and overhead.
    pub sky_horizon: [f32; 3],
    pub fog_color: [f32; 3],
    /// Exponential fog density, 1/m.
    pub fog_density: f32,
    /// 0 dry … 1 soaked: darker, glossier road.
    pub wetness: f32,
    /// Colour saturation multiplier.
    pub saturation: f32,
    /// Overall exposure multiplier.
    pub exposure: f32,
    /// Strength of the car's headlights (0: off), a cone ahead of the camera.
    pub headlights: f32,
    /// Rain streaks across the image, 0 (none) … 1 (a downpour).
    pub rain: f32,
}

impl WeatherParams {
    // Long because it is a table: one literal per weather.
    pub fn preset(w: Weather) -> Self {
        match w {
            Weather::Clear => WeatherParams {
                sun_dir: [0.4, 0.3, 0.85],
                sun_color: [1.0, 0.97, 0.9],
                ambient: [0.42, 0.45, 0.52],
                sky_horizon: [0.62, 0.76, 0.95],
                fog_color: [0.7, 0.8, 0.95],
                fog_density: 0.002,
                wetness: 0.0,
                saturation: 1.0,
                exposure: 1.0,
                headlights: 0.0,
                rain: 0.0,
            },
            Weather::Overcast => WeatherParams {
                sun_dir: [0.1, 0.2, 0.97],
                sun_color: [0.25, 0.25, 0.27],
                ambient: [0.62, 0.63, 0.66],
                sky_horizon: [0.72, 0.73, 0.75],
                fog_color: [0.7, 0.71, 0.73],
                fog_density: 0.006,
                wetness: 0.1,
                saturation: 0.65,
                exposure: 0.95,
                headlights: 0.0,
                rain: 0.0,
            },
            Weather::Wet => WeatherParams {
                sun_dir: [-0.3, 0.4, 0.86],
                sun_color: [0.35, 0.36, 0.4],
                ambient: [0.4, 0.42, 0.47],
                sky_horizon: [0.5, 0.53, 0.58],
                fog_color: [0.48, 0.5, 0.55],
                fog_density: 0.012,
                wetness: 1.0,
                saturation: 0.75,
                exposure: 0.85,
                headlights: 0.0,
                rain: 0.0,
            },
            Weather::Sunset => WeatherParams {
                sun_dir: [-0.9, 0.25, 0.12],
                sun_color: [1.0, 0.55, 0.3],
                ambient: [0.34, 0.3, 0.36],
                sky_horizon: [0.93, 0.6, 0.42],
                fog_color: [0.8, 0.58, 0.48],
                fog_density: 0.004,
                wetness: 0.0,
                saturation: 1.1,
                exposure: 0.95,
                headlights: 0.0,
                rain: 0.0,
            },
            Weather::Fog => WeatherParams {
                sun_dir: [0.2, 0.3, 0.93],
                sun_color: [0.3, 0.3, 0.3],
                ambient: [0.62, 0.62, 0.63],
                sky_horizon: [0.8, 0.8, 0.81],
                fog_color: [0.8, 0.8, 0.81],
                fog_density: 0.045,
                wetness: 0.3,
                saturation: 0.7,
                exposure: 1.0,
                headlights: 0.0,
                rain: 0.0,
            },
            Weather::Night => WeatherParams {
                sun_dir: [0.3, -0.4, 0.86],
                sun_color: [0.05, 0.06, 0.1],
                ambient: [0.05, 0.06, 0.09],
                sky_horizon: [0.03, 0.04, 0.08],
                fog_color: [0.02, 0.03, 0.05],
                fog_density: 0.015,
                wetness: 0.2,
                saturation: 0.7,
                exposure: 1.0,
                headlights: 2.2,
                rain: 0.0,
            },
            Weather::HeavyRain => WeatherParams {
                sun_dir: [0.1, 0.3, 0.95],
                sun_color: [0.18, 0.18, 0.2],
                ambient: [0.36, 0.38, 0.42],
                sky_horizon: [0.4, 0.42, 0.46],
                fog_color: [0.42, 0.44, 0.48],
                fog_density: 0.03,
                wetness: 1.0,
                saturation: 0.5,
                exposure: 0.75,
                headlights: 0.4,
                rain: 0.8,
            },
        }
    }
}
