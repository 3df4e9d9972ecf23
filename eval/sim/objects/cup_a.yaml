name: cup_a
known: true
description: knurled plastic cup
outline: {kind: rect, size_mm: [84, 96]}
visual: {kind: label, base: 90, contrast: 0.5, density: 0.8}
tactile: {kind: knurl, amplitude_mm: 0.12, period_mm: 1.6, angle_deg: 45, roughness_mm: 0.04}
