name: cup_b
known: false
description: ribbed paper cup
outline: {kind: rect, size_mm: [76, 90]}
visual: {kind: print, base: 220, contrast: 0.5, density: 0.7}
tactile: {kind: knurl, amplitude_mm: 0.10, period_mm: 2.0, angle_deg: 60, roughness_mm: 0.05}
