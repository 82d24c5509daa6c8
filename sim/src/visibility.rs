//! Line of sight past parked vehicles: what the car's front can see, and
//! where a pedestrian it cannot see could be standing.
//!
//! The viewpoint is the centre of the car's front; a point is hidden when
//! the segment from the viewpoint to it passes through an occluder box
//! (touching an edge does not hide). Nothing here allocates.

use crate::scene::Occluder;

/// True when the segment `from → to` passes through no occluder.
#[inline]
pub fn line_of_sight_clear(from: (f32, f32), to: (f32, f32), occluders: &[Occluder]) -> bool {
    occluders.iter().all(|o| !segment_hits_box(from, to, o))
}

/// Slab test: does the segment `a → b` pass through the open interior of
/// the box?
#[inline]
pub fn segment_hits_box(a: (f32, f32), b: (f32, f32), o: &Occluder) -> bool {
    let (mut t0, mut t1) = (0.0f32, 1.0f32);
    for (start, delta, lo, hi) in [
        (a.0, b.0 - a.0, o.x_min, o.x_max),
        (a.1, b.1 - a.1, o.y_min, o.y_max),
    ] {
        if delta == 0.0 {
            if start <= lo || start >= hi {
                return false;
            }
            continue;
        }
        let (mut ta, mut tb) = ((lo - start) / delta, (hi - start) / delta);
        if ta > tb {
            std::mem::swap(&mut ta, &mut tb);
        }
        t0 = t0.max(ta);
        t1 = t1.min(tb);
        if t0 >= t1 {
            return false;
        }
    }
    true
}

/// On the line `x` beyond an occluder (`x >= o.x_max`, viewpoint before
/// `o.x_max`), the edge of the occluder's shadow nearest to the
/// viewpoint's y: every hidden point of that line lies beyond it, seen
/// from the viewpoint (below it for an occluder below the viewpoint, above
/// it otherwise). `None` when the occluder hides nothing on that line
/// (viewpoint past it, or level with it).
#[inline]
pub fn shadow_edge(front: (f32, f32), o: &Occluder, x: f32) -> Option<f32> {
    let (fx, fy) = front;
    if fx >= o.x_max || x < o.x_max {
        return None;
    }
    // The shadow's edge nearest the viewpoint is the ray through the far
    // corner on the viewpoint's side (see docs/safety.md, occlusion).
    let corner_y = if o.y_max <= fy {
        o.y_max
    } else if o.y_min >= fy {
        o.y_min
    } else {
        return None;
    };
    Some(fy + (corner_y - fy) * (x - fx) / (o.x_max - fx))
}

#[cfg(test)]
mod tests {
    use super::*;

    const VAN: Occluder = Occluder {
        x_min: 20.0,
        x_max: 25.0,
        y_min: -5.3,
        y_max: -3.6,
    };

    #[test]
    fn a_van_hides_what_is_behind_it_only() {
        let front = (10.0, -1.75);
        // Straight behind the van, on the sidewalk.
        assert!(!line_of_sight_clear(front, (26.0, -5.0), &[VAN]));
        // In the lane and in front of the van: seen.
        assert!(line_of_sight_clear(front, (26.0, -1.75), &[VAN]));
        assert!(line_of_sight_clear(front, (18.0, -5.0), &[VAN]));
        // Beside the van, between it and the lane.
        assert!(line_of_sight_clear(front, (22.0, -3.5), &[VAN]));
        // Once the car's front is past the van, nothing ahead is hidden.
        assert!(line_of_sight_clear((25.5, -1.75), (30.0, -5.0), &[VAN]));
    }

    #[test]
    fn the_shadow_edge_is_the_ray_through_the_far_corner() {
        let front = (10.0, -1.75);
        let edge = shadow_edge(front, &VAN, 30.0).unwrap();
        // Points just beyond the edge are hidden, just before it seen.
        assert!(!line_of_sight_clear(front, (30.0, edge - 0.01), &[VAN]));
        assert!(line_of_sight_clear(front, (30.0, edge + 0.01), &[VAN]));
        // Moving closer, the shadow recedes from the lane.
        let closer = shadow_edge((15.0, -1.75), &VAN, 30.0).unwrap();
        assert!(closer < edge);
        assert_eq!(shadow_edge((26.0, -1.75), &VAN, 30.0), None);
        // A van on the far side casts its shadow upwards.
        let far = Occluder {
            y_min: 0.5,
            y_max: 2.3,
            ..VAN
        };
        let e = shadow_edge(front, &far, 30.0).unwrap();
        assert!(!line_of_sight_clear(front, (30.0, e + 0.01), &[far]));
        assert!(line_of_sight_clear(front, (30.0, e - 0.01), &[far]));
    }
}
