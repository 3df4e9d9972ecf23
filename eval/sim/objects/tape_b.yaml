name: tape_b
known: false
description: narrower roll of masking tape with a rough crepe surface
outline: {kind: ellipse, size_mm: [78, 78]}
visual: {kind: print, base: 200, contrast: 0.35, density: 0.5}
tactile: {kind: rings, amplitude_mm: 0.10, period_mm: 0.9, roughness_mm: 0.07}
