name: box_b
known: true
description: small tea box with a large printed label
outline: {kind: rect, size_mm: [60, 66]}
visual: {kind: label, base: 200, contrast: 0.8, density: 1.5, label_fraction: 0.8}
tactile: {kind: flat, roughness_mm: 0.003}
