"""datagen: scene configs -> Mitsuba polarised spectral renders -> BOP + polarimetric datasets."""
