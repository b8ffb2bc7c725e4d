"""bucketfill.models"""
