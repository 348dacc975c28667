name: rigid
