name: orange_triangle
known: true
small: true
description: small orange plastic triangle; its edges and corner are the tactile features
outline: {kind: polygon, points_mm: [[-26, -18], [26, -18], [0, 27]]}
visual: {kind: plain, base: 140, contrast: 0.1}
tactile: {kind: bumps, amplitude_mm: 0.02, period_mm: 2.0, roughness_mm: 0.02}
